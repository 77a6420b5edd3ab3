//! The fuzz target `capi_pointcloud2` (fuzz/, issue 39): the C entry of point clouds, from the
//! borrowed `LmscPointCloud2` a C caller fills in to the voxel grid, with the code
//! `lmsc_complete_points` runs before the model. The fuzzer controls every value a caller could put
//! in the struct; what it cannot fake is a pointer that lies about its length, which is the caller's
//! contract (`# Safety`), so the pointers here always describe the bytes they point to.

use crate::complete::{read_pose, voxelize, LmscPointCloud2, LmscPointField};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::voxelize::VoxelizeStats;
use std::ffi::CString;

/// Bytes as a cloud: byte 0 the field count (mod 6); per field a name length (mod 16), the name's
/// bytes (anything, cut at a NUL), offset u32, datatype u8, count u32; then point_step, row_step,
/// width, height (u32 each) and a flags byte (bit 0 big-endian, bit 1 dense, bit 2 a pose: the next
/// 128 bytes as 16 doubles); the rest is the data. Returns the voxelizer's figures when the cloud
/// was accepted (the replay test checks the seeds get that far).
#[doc(hidden)]
pub fn pointcloud2(data: &[u8]) -> Option<VoxelizeStats> {
    let mut r = Reader(data);
    let nfields = usize::from(r.u8() % 6);
    let mut names = Vec::with_capacity(nfields);
    let mut fields = Vec::with_capacity(nfields);
    for _ in 0..nfields {
        let len = usize::from(r.u8() % 16);
        let raw = r.take(len);
        let cut = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
        let name = CString::new(&raw[..cut]).unwrap_or_default();
        fields.push(LmscPointField {
            name: name.as_ptr(),
            offset: r.u32(),
            datatype: r.u8(),
            count: r.u32(),
        });
        names.push(name);
    }
    let (point_step, row_step, width, height) = (r.u32(), r.u32(), r.u32(), r.u32());
    let flags = r.u8();
    let pose: Option<Vec<f64>> = (flags & 4 != 0).then(|| {
        (0..16)
            .map(|_| f64::from_le_bytes(r.take(8).try_into().unwrap_or([0; 8])))
            .collect()
    });
    let rest = r.0;
    let cloud = LmscPointCloud2 {
        fields: if fields.is_empty() {
            std::ptr::null()
        } else {
            fields.as_ptr()
        },
        num_fields: fields.len(),
        point_step,
        row_step,
        width,
        height,
        is_bigendian: flags & 1,
        is_dense: flags & 2,
        data: rest.as_ptr(),
        data_len: rest.len(),
    };
    let pose_ptr = pose.as_ref().map_or(std::ptr::null(), |p| p.as_ptr());
    // SAFETY: every pointer above describes memory that lives to the end of this function: `fields`
    // holds `num_fields` entries whose names are NUL-terminated (`names`), `data` has `data_len`
    // bytes, and the pose is NULL or 16 doubles.
    let pose = unsafe { read_pose(pose_ptr) }.ok()?;
    // The first 6.4 m ahead, the lowest 1.6 m: a grid 8x smaller than KITTI's that real points reach.
    let dims = GridDims {
        x: 32,
        y: 256,
        z: 8,
    };
    let v = unsafe { voxelize(&cloud, pose.as_ref(), dims) }.ok()?;
    Some(v.stats)
}

/// Reads the fuzz input front to back, zeros past its end.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> &'a [u8] {
        let (head, tail) = self.0.split_at(n.min(self.0.len()));
        self.0 = tail;
        head
    }
    fn u8(&mut self) -> u8 {
        self.take(1).first().copied().unwrap_or(0)
    }
    fn u32(&mut self) -> u32 {
        let mut b = [0u8; 4];
        let got = self.take(4);
        b[..got.len()].copy_from_slice(got);
        u32::from_le_bytes(b)
    }
}
