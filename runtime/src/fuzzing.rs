//! Entry points for the fuzz targets (`fuzz/`, `cargo +nightly fuzz`) and for the stable replay of
//! their committed corpus (`runtime/tests/fuzz_corpus.rs`): one function per reader of outside data,
//! so the fuzzer and CI exercise the very same calls. Not an API: each takes arbitrary bytes, calls
//! the reader, and accepts `Ok` and `Err` alike; a panic, an abort or UB is the finding. Each reader
//! is called in its in-memory `parse_*` form, the very parser its `read_*` file form calls, so a
//! target runs thousands of inputs a second; [`scratch_file`] remains for readers that only take a
//! path (the ROS 1 bag reader maps its file).
//!
//! The `lmsc.*` metadata is fuzzed through its two parsers, [`crate::contract::GraphContract::parse`]
//! and [`crate::native::NativeSpec::parse`]; `engine::metadata` only checks their results against an
//! ONNX Runtime session, which a fuzzer cannot make per input.

use crate::contract::GraphContract;
use crate::engine::tuning::Tuning;
use crate::formats::pointcloud2::{voxelize_cloud, PointCloud2, PointField};
use crate::formats::{npy, pcd, poses, velodyne, voxel};
use crate::grid::GridDims;
use crate::manifest::Manifest;
use crate::native::conv2d::Conv2d;
use crate::native::encoder::Conv3x3;
use crate::native::head::Head;
use crate::native::simd::Isa;
use crate::native::stem::Stem;
use crate::native::NativeSpec;
use std::cell::RefCell;
use std::io;
use std::path::{Path, PathBuf};

/// One entry: arbitrary bytes in, `Err` only when the scratch file cannot be written.
pub type Entry = fn(&[u8]) -> io::Result<()>;

/// Every target, by name: the fuzz crate's binaries and the corpus folders are named so.
pub const TARGETS: &[(&str, Entry)] = &[
    ("velodyne", velodyne),
    ("pcd", pcd),
    ("pointcloud2", pointcloud2),
    ("npy", npy),
    ("voxel", voxel),
    ("poses", poses),
    ("manifest", manifest),
    ("tuning", tuning),
    ("contract", contract),
    ("native_spec", native_spec),
];

thread_local! {
    static SCRATCH: RefCell<Option<PathBuf>> = const { RefCell::new(None) };
}

/// Writes `data` to `name` in this thread's scratch folder (made once, under the temp dir).
pub fn scratch_file(name: &str, data: &[u8]) -> io::Result<PathBuf> {
    let dir = SCRATCH.with(|s| -> io::Result<PathBuf> {
        let mut s = s.borrow_mut();
        if let Some(d) = s.as_ref() {
            return Ok(d.clone());
        }
        let d = std::env::temp_dir().join(format!(
            "lmsc-fuzz-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&d)?;
        *s = Some(d.clone());
        Ok(d)
    })?;
    let path = dir.join(name);
    std::fs::write(&path, data)?;
    Ok(path)
}

/// A velodyne `.bin` scan, and the same bytes as per-point `.label`s.
pub fn velodyne(data: &[u8]) -> io::Result<()> {
    if let Ok(points) = velodyne::parse_scan(data, Path::new("scan.bin")) {
        assert_eq!(
            points.len() * 16,
            data.len(),
            "parse_scan: points for bytes"
        );
    }
    for n in [data.len() / 4, data.len() / 16, 1] {
        let _ = velodyne::parse_point_labels(data, n, Path::new("scan.label"));
    }
    Ok(())
}

/// A `.pcd` file, any of its encodings (ascii, binary, binary_compressed).
pub fn pcd(data: &[u8]) -> io::Result<()> {
    let _ = pcd::parse_pcd(data);
    Ok(())
}

fn u32_at(data: &[u8], at: usize) -> u32 {
    let mut b = [0u8; 4];
    for (i, v) in b.iter_mut().enumerate() {
        *v = data.get(at + i).copied().unwrap_or(0);
    }
    u32::from_le_bytes(b)
}

/// A `sensor_msgs/PointCloud2` as the C API and the nodes hand it over: byte 0 the field count
/// (mod 6), 10 bytes per field (name, offset, datatype, count), then point_step, row_step, width,
/// height and a flags byte (bit 0: big-endian), the rest the data. Validated, then voxelized.
pub fn pointcloud2(data: &[u8]) -> io::Result<()> {
    const NAMES: [&str; 6] = ["x", "y", "z", "intensity", "rgb", ""];
    let nfields = usize::from(data.first().copied().unwrap_or(0) % 6);
    let fields: Vec<PointField<'_>> = (0..nfields)
        .map(|i| {
            let at = 1 + 10 * i;
            PointField {
                name: NAMES[usize::from(data.get(at).copied().unwrap_or(0) % 6)],
                offset: u32_at(data, at + 1),
                datatype: data.get(at + 5).copied().unwrap_or(0),
                count: u32_at(data, at + 6),
            }
        })
        .collect();
    let at = 1 + 10 * nfields;
    let flags = data.get(at + 16).copied().unwrap_or(0);
    let cloud = PointCloud2 {
        fields: &fields,
        point_step: u32_at(data, at),
        row_step: u32_at(data, at + 4),
        width: u32_at(data, at + 8),
        height: u32_at(data, at + 12),
        is_bigendian: flags & 1 != 0,
        is_dense: flags & 2 != 0,
        data: data.get(at + 17..).unwrap_or(&[]),
    };
    if cloud.layout().is_ok() {
        let dims = GridDims {
            x: 32,
            y: 256,
            z: 8,
        };
        let _ = voxelize_cloud(&cloud, None, dims);
    }
    Ok(())
}

/// A `.npy` array read as one of the element types the project reads, chosen by the length (each
/// read parses the header afresh, most of an input's time, so one read per input runs 4x as many).
pub fn npy(data: &[u8]) -> io::Result<()> {
    let name = Path::new("array.npy");
    let _ = match data.len() % 4 {
        0 => npy::parse_npy::<u8>(data, name).map(drop),
        1 => npy::parse_npy::<u16>(data, name).map(drop),
        2 => npy::parse_npy::<f32>(data, name).map(drop),
        _ => npy::parse_npy_shaped::<f32>(data, &[2, 3], name).map(drop),
    };
    Ok(())
}

/// Voxel files (`.bin/.invalid/.occluded` bit-packed, `.label` uint16): bytes 0..3 choose small
/// dims (1..=16 each), the rest is the file; also read at the SemanticKITTI dims.
pub fn voxel(data: &[u8]) -> io::Result<()> {
    let dim = |i: usize| usize::from(data.get(i).copied().unwrap_or(0) % 16) + 1;
    let small = GridDims {
        x: dim(0),
        y: dim(1),
        z: dim(2),
    };
    let file = data.get(3..).unwrap_or(&[]);
    let name = Path::new("000000.bin");
    for dims in [small, GridDims::SEMANTIC_KITTI] {
        let _ = voxel::parse_packed(file, dims, name);
        let _ = voxel::parse_occupancy(file, dims, voxel::Release::V1_0, name);
        let _ = voxel::parse_labels_raw(file, dims, name);
        let _ = voxel::parse_labels_remapped(file, dims, name);
    }
    Ok(())
}

/// `poses.txt` and `calib.txt`.
pub fn poses(data: &[u8]) -> io::Result<()> {
    let _ = poses::parse_poses(data, Path::new("poses.txt"));
    let _ = poses::parse_calib(data, Path::new("calib.txt"));
    Ok(())
}

/// A models folder's `manifest.json`.
pub fn manifest(data: &[u8]) -> io::Result<()> {
    let dir = Path::new("models");
    if let Ok(m) = Manifest::parse(data, &dir.join(crate::manifest::MANIFEST_NAME)) {
        let _ = m.checkpoint_in(dir);
    }
    Ok(())
}

/// A models folder's `tuning.json`.
pub fn tuning(data: &[u8]) -> io::Result<()> {
    let _ = Tuning::parse(
        data,
        &Path::new("models").join(crate::engine::tuning::TUNING_NAME),
    );
    Ok(())
}

/// A graph's `lmsc.*` metadata as `key=value` lines (the graph contract).
pub fn contract(data: &[u8]) -> io::Result<()> {
    let text = String::from_utf8_lossy(data);
    let pairs: Vec<(&str, &str)> = text.lines().filter_map(|l| l.split_once('=')).collect();
    let get = |k: &str| {
        pairs
            .iter()
            .find(|(key, _)| *key == k)
            .map(|(_, v)| v.replace("\\n", "\n"))
    };
    if let Ok(c) = GraphContract::parse("fuzz.onnx", get) {
        let _ = c.to_pairs();
    }
    Ok(())
}

/// A graph's `lmsc.native` metadata (JSON with base64 weights): parsed, every blob decoded, and the
/// kernels it describes built on a tiny grid, the head run once.
pub fn native_spec(data: &[u8]) -> io::Result<()> {
    let text = String::from_utf8_lossy(data);
    let Ok(spec) = NativeSpec::parse(&text) else {
        return Ok(());
    };
    let _ = spec.unsupported();
    let isa = Isa::detect();
    if let Some(stem) = &spec.stem {
        if let Ok(w) = stem.conv.decode("stem") {
            let _ = Stem::new(&w, 4, isa);
            let _ = Conv2d::new(&w, true, isa);
        }
        if let Some(Ok(w)) = stem.next.as_ref().map(|n| n.conv.decode("next")) {
            let _ = Conv3x3::new(&w, &[0.5; 8], isa);
        }
    }
    let h = &spec.head;
    let blobs = |v: &[crate::native::Blob]| -> crate::Result<Vec<_>> {
        v.iter().map(|b| b.decode("head")).collect()
    };
    let (Ok(c0), Ok(c1), Ok(c2), Ok(cc)) = (
        h.conv0.decode("head"),
        blobs(&h.conv1),
        blobs(&h.conv2),
        h.conv_classes.decode("head"),
    ) else {
        return Ok(());
    };
    let dims = [2, 3, 4];
    if let Ok(head) = Head::new(dims, &c0, &c1, &c2, &cc, &h.dilations, isa) {
        let n = 24;
        let map: Vec<f32> = (0..n).map(|i| i as f32 / 8.0).collect();
        let mut labels = vec![0u8; n];
        if let Ok(mut scratch) = head.scratch() {
            let _ = head.run(&map, &mut scratch, &mut labels, None, None, None);
        }
    }
    Ok(())
}
