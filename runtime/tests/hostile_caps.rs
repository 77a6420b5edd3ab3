//! Hostile inputs against the absolute caps (`lmsc_runtime::limits`): a small file or message that
//! declares tens of millions of points is refused before anything is allocated for them. Each test
//! prints the process's peak RSS and requires it under 200 MB (its own binary, so no other test's
//! memory counts).

use lmsc_runtime::formats::pcd::parse_pcd;
use lmsc_runtime::formats::pointcloud2::{datatype, PointCloud2, PointField};
use lmsc_runtime::formats::velodyne::read_scan;
use lmsc_runtime::limits::Limits;

const PEAK_MB: f64 = 200.0;

fn assert_small_peak(what: &str) {
    let mib = lmsc_runtime::host::peak_rss_mib().expect("/proc/self/status has VmHWM");
    let mb = mib * 1.048_576;
    println!("{what}: peak RSS {mb:.1} MB");
    assert!(mb < PEAK_MB, "{what}: peak RSS {mb:.1} MB");
}

/// A binary_compressed PCD of x, y, z float32 declaring `points`, with a `compressed`-byte section of
/// junk: the sizes agree with each other and with LZF's expansion bound, so only the points cap stops it.
fn compressed_pcd(points: u64, compressed: u32) -> Vec<u8> {
    let raw = (points * 12) as u32;
    let mut f = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\n\
         HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary_compressed\n"
    )
    .into_bytes();
    f.extend_from_slice(&compressed.to_le_bytes());
    f.extend_from_slice(&raw.to_le_bytes());
    f.extend((0..compressed).map(|i| (i % 251) as u8));
    f
}

#[test]
fn a_small_pcd_declaring_tens_of_millions_of_points_is_refused_before_allocating() {
    // 30 M points = 360 MB unpacked, from 3.4 MiB (within LZF's 132x bound).
    let file = compressed_pcd(30_000_000, 3_400 << 10);
    assert!(file.len() < 4 << 20);
    let err = parse_pcd(&file).unwrap_err().to_string();
    assert!(
        err.contains("30000000 points") && err.contains("LMSC_MAX_POINTS"),
        "{err}"
    );
    assert_small_peak("binary_compressed PCD declaring 30 M points");
}

#[test]
fn a_velodyne_file_with_more_points_than_the_cap_is_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.bin");
    // Sparse: the size says 16 bytes x (cap + 1) points, the disk holds nothing.
    let f = std::fs::File::create(&path).unwrap();
    f.set_len(16 * (Limits::DEFAULT.max_points as u64 + 1))
        .unwrap();
    let err = read_scan(&path).unwrap_err().to_string();
    assert!(err.contains("LMSC_MAX_POINTS"), "{err}");
    assert_small_peak("velodyne .bin of cap + 1 points");
}

#[test]
fn a_pointcloud2_declaring_more_points_than_the_cap_is_refused() {
    let fields = [
        PointField {
            name: "x",
            offset: 0,
            datatype: datatype::FLOAT32,
            count: 1,
        },
        PointField {
            name: "y",
            offset: 4,
            datatype: datatype::FLOAT32,
            count: 1,
        },
        PointField {
            name: "z",
            offset: 8,
            datatype: datatype::FLOAT32,
            count: 1,
        },
    ];
    let cloud = PointCloud2 {
        fields: &fields,
        point_step: 12,
        row_step: 12 * 65_536,
        width: 65_536,
        height: 65_536,
        is_bigendian: false,
        is_dense: true,
        data: &[],
    };
    let err = cloud.layout().unwrap_err().to_string();
    assert!(
        err.contains("PointCloud2") && err.contains("LMSC_MAX_POINTS"),
        "{err}"
    );
    assert_small_peak("PointCloud2 declaring 4 G points");
}

#[test]
fn threads_and_sessions_beyond_their_caps_are_refused_at_open() {
    use lmsc_runtime::engine::{Engine, EngineOptions};
    let contract = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/contract");
    let caps = Limits::DEFAULT;
    for (opts, needle) in [
        (
            EngineOptions {
                threads: Some(caps.max_threads + 1),
                ..Default::default()
            },
            "LMSC_MAX_THREADS",
        ),
        (
            EngineOptions {
                sessions_per_graph: caps.max_sessions + 1,
                ..Default::default()
            },
            "LMSC_MAX_SESSIONS",
        ),
        (
            EngineOptions {
                sessions_per_graph: 0,
                ..Default::default()
            },
            "sessions_per_graph is 0",
        ),
    ] {
        let err = Engine::open_with(&contract, &opts).unwrap_err();
        assert!(
            matches!(err, lmsc_runtime::Error::InvalidInput(_)),
            "{err:?}"
        );
        assert!(err.to_string().contains(needle), "{err}");
    }
}

#[test]
fn a_tuning_file_beyond_its_cap_is_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let f = std::fs::File::create(dir.path().join("tuning.json")).unwrap();
    f.set_len(Limits::DEFAULT.max_tuning_bytes + 1).unwrap();
    let err = lmsc_runtime::engine::tuning::Tuning::read(dir.path())
        .unwrap_err()
        .to_string();
    assert!(err.contains("LMSC_MAX_TUNING_BYTES"), "{err}");
    assert_small_peak("tuning.json of cap + 1 bytes");
}
