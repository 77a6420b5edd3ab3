//! Completing a scene from C: a borrowed PointCloud2 or a grid in, an owned [`LmscCompletion`] out.

use crate::args::{bytes, deref, scale_of, text};
use crate::engine::LmscEngine;
use crate::size_t;
use crate::status::{at_run, bad_argument, guard, null, Failure};
use lmsc_runtime::embed::{check_point_input, complete_grid, SceneCompletion};
use lmsc_runtime::formats::pointcloud2::{voxelize_cloud, PointCloud2, PointField};
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::grid::Scale;
use lmsc_runtime::voxelize::{SensorPose, Voxelized};
use std::ffi::c_char;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// One `sensor_msgs/PointField`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscPointField {
    /// NUL-terminated UTF-8 name ("x", "y", "z", "intensity", ...).
    pub name: *const c_char,
    pub offset: u32,
    /// One of `LMSC_INT8` .. `LMSC_FLOAT64`.
    pub datatype: u8,
    pub count: u32,
}

/// A `sensor_msgs/PointCloud2` message, borrowed: fill it from the message without copying `data`.
/// x, y and z must be float32 or float64; other fields are skipped.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscPointCloud2 {
    pub fields: *const LmscPointField,
    pub num_fields: size_t,
    pub point_step: u32,
    pub row_step: u32,
    pub width: u32,
    pub height: u32,
    /// Non-zero: multi-byte values are big-endian.
    pub is_bigendian: u8,
    /// The publisher's claim; NaN points are dropped either way.
    pub is_dense: u8,
    pub data: *const u8,
    /// Bytes at `data`; must equal `row_step * height`.
    pub data_len: size_t,
}

/// A non-empty output voxel: its centre (metres) and class.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmscVoxelCentre {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    /// Training class, 1 .. num_classes - 1 (see `lmsc_engine_class`).
    pub class_id: u8,
}

/// A completed scene at one scale. Owned by the library: free with `lmsc_completion_free`.
#[repr(C)]
#[derive(Debug)]
pub struct LmscCompletion {
    /// Scale factor: 1, 2, 4 or 8.
    pub scale: u32,
    /// Output grid, voxels along x, y, z.
    pub dims: [u32; 3],
    /// Edge of one output voxel, metres.
    pub voxel_size: f32,
    /// Grid-frame position of the grid's minimum corner, metres.
    pub origin: [f32; 3],
    /// `dims[0] * dims[1] * dims[2]` classes (0 = empty), index `(x * dims[1] + y) * dims[2] + z`.
    pub labels: *const u8,
    pub num_labels: size_t,
    /// The non-empty voxels' centres, in label order; in the sensor frame when a pose was given, else in
    /// the grid frame (which then is the sensor frame).
    pub centres: *const LmscVoxelCentre,
    pub num_centres: size_t,
    /// Points in the input cloud (0 for a grid input).
    pub points_in: size_t,
    /// Points that passed the filters and landed in the grid.
    pub points_kept: size_t,
}

/// The allocation behind an `LmscCompletion*`: the public part first, so the pointers are the same.
#[repr(C)]
pub(crate) struct OwnedCompletion {
    public: LmscCompletion,
    labels: Vec<u8>,
    centres: Vec<LmscVoxelCentre>,
}

/// Reads a borrowed PointCloud2 and calls `f` with it (the field list is copied, the data is not).
///
/// # Safety
/// As `lmsc_complete_points`.
unsafe fn with_cloud<T>(
    c: &LmscPointCloud2,
    f: impl FnOnce(&PointCloud2<'_>) -> Result<T, Failure>,
) -> Result<T, Failure> {
    let bad = Failure::invalid;
    if c.fields.is_null() && c.num_fields != 0 {
        return Err(null("cloud->fields"));
    }
    if !c.fields.is_aligned() {
        return Err(bad(
            "cloud->fields is not aligned for LmscPointField".to_string()
        ));
    }
    if c.num_fields > 4096 {
        return Err(bad(format!(
            "cloud->num_fields is {}: no point has that many fields",
            c.num_fields
        )));
    }
    let raw: &[LmscPointField] = if c.num_fields == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(c.fields, c.num_fields) }
    };
    let mut fields = Vec::with_capacity(raw.len());
    for (i, rf) in raw.iter().enumerate() {
        let name = unsafe { text(rf.name, &format!("cloud->fields[{i}].name")) }?;
        fields.push(PointField {
            name,
            offset: rf.offset,
            datatype: rf.datatype,
            count: rf.count,
        });
    }
    let data = unsafe { bytes(c.data, c.data_len, "cloud->data") }?;
    f(&PointCloud2 {
        fields: &fields,
        point_step: c.point_step,
        row_step: c.row_step,
        width: c.width,
        height: c.height,
        is_bigendian: c.is_bigendian != 0,
        is_dense: c.is_dense != 0,
        data,
    })
}

/// Hands a completion to C.
fn publish(s: SceneCompletion, pose: Option<&SensorPose>, out: *mut *mut LmscCompletion) {
    let mut centres = Vec::with_capacity(s.occupied());
    s.for_each_centre(pose, |c| {
        centres.push(LmscVoxelCentre {
            x: c.xyz[0],
            y: c.xyz[1],
            z: c.xyz[2],
            class_id: c.class,
        })
    });
    let input = s.input.unwrap_or_default();
    let owned = Box::new(OwnedCompletion {
        public: LmscCompletion {
            scale: s.scale.factor() as u32,
            dims: [s.dims.x as u32, s.dims.y as u32, s.dims.z as u32],
            voxel_size: s.voxel_size,
            origin: s.origin,
            labels: s.labels.as_ptr(),
            num_labels: s.labels.len(),
            centres: centres.as_ptr(),
            num_centres: centres.len(),
            points_in: input.points,
            points_kept: input.kept,
        },
        labels: s.labels,
        centres,
    });
    // Moving the Vecs into the box kept their heap buffers, so the pointers above stay valid.
    unsafe { out.write_unaligned(Box::into_raw(owned).cast::<LmscCompletion>()) };
}

/// Checks that the engine has `scale` loaded: asking for another one is the caller's mistake.
fn loaded(e: &LmscEngine, scale: Scale) -> Result<(), Failure> {
    e.engine.info(scale).map(|_| ()).map_err(bad_argument)
}

/// `sensor_to_grid` as a rigid pose: NULL is none.
///
/// # Safety
/// `sensor_to_grid` is NULL or points to 16 readable doubles.
pub(crate) unsafe fn read_pose(sensor_to_grid: *const f64) -> Result<Option<SensorPose>, Failure> {
    if sensor_to_grid.is_null() {
        return Ok(None);
    }
    let mut m = [[0f64; 4]; 4];
    for (i, v) in m.iter_mut().flatten().enumerate() {
        *v = unsafe { sensor_to_grid.add(i).read_unaligned() };
    }
    SensorPose::from_matrix(m).map(Some).map_err(bad_argument)
}

/// The borrowed cloud, checked and voxelized into `grid`: all of `lmsc_complete_points` before the
/// model runs (the fuzz target `capi_pointcloud2` drives it).
///
/// # Safety
/// As `lmsc_complete_points` for `cloud`.
pub(crate) unsafe fn voxelize(
    cloud: &LmscPointCloud2,
    pose: Option<&SensorPose>,
    grid: GridDims,
) -> Result<Voxelized, Failure> {
    unsafe {
        with_cloud(cloud, |c| {
            voxelize_cloud(c, pose, grid).map_err(bad_argument)
        })
    }
}

/// Voxelizes a PointCloud2 (the SemanticKITTI filters: 2.5-70 m, the ego-car box, NaN points) and
/// completes it at `scale` (1, 2, 4 or 8). `sensor_to_grid` is NULL (the sensor is mounted like KITTI's
/// HDL-64E) or 16 doubles, a row-major rigid 4x4 transform from the sensor frame into the grid frame.
/// On success `*out` holds the completion (free with `lmsc_completion_free`); on failure NULL.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `cloud` points to an `LmscPointCloud2` whose `fields` hold
/// `num_fields` entries with NUL-terminated names and whose `data` holds `data_len` readable bytes;
/// `sensor_to_grid` is NULL or points to 16 doubles; `out` points to writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_complete_points(
    engine: *const LmscEngine,
    cloud: *const LmscPointCloud2,
    sensor_to_grid: *const f64,
    scale: u32,
    out: *mut *mut LmscCompletion,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let e = unsafe { deref(engine, "engine") }?;
        let c = unsafe { deref(cloud, "cloud") }?;
        let scale = scale_of(scale)?;
        let pose = unsafe { read_pose(sensor_to_grid) }?;
        loaded(e, scale)?;
        check_point_input(&e.engine, scale).map_err(bad_argument)?;
        let v = unsafe { voxelize(c, pose.as_ref(), e.engine.grid()) }?;
        // What is left to fail is the model run: the grid is valid by construction.
        let mut s = complete_grid(&e.engine, &v.grid, scale).map_err(at_run)?;
        s.input = Some(v.stats);
        publish(s, pose.as_ref(), out);
        Ok(())
    })
}

/// Completes a 0/1 occupancy grid (`len` bytes, the engine's input dims, file layout
/// `(x * Y + y) * Z + z`) at `scale` (1, 2, 4 or 8). On success `*out` holds the completion.
///
/// # Safety
/// `engine` comes from `lmsc_engine_open`; `occupancy` points to `len` readable bytes; `out` points to
/// writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_complete_grid(
    engine: *const LmscEngine,
    occupancy: *const u8,
    len: size_t,
    scale: u32,
    out: *mut *mut LmscCompletion,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let e = unsafe { deref(engine, "engine") }?;
        if occupancy.is_null() {
            return Err(null("occupancy"));
        }
        let grid = unsafe { bytes(occupancy, len, "occupancy") }?;
        let scale = scale_of(scale)?;
        loaded(e, scale)?;
        let want = e.engine.grid();
        if grid.len() != want.len() {
            return Err(Failure::invalid(format!(
                "occupancy holds {} bytes but the engine's grid {want} has {} voxels",
                grid.len(),
                want.len()
            )));
        }
        lmsc_runtime::grid::ensure_binary(grid).map_err(bad_argument)?;
        let s = complete_grid(&e.engine, grid, scale).map_err(at_run)?;
        publish(s, None, out);
        Ok(())
    })
}

/// Frees a completion (NULL is ignored).
///
/// # Safety
/// `completion` is NULL or a pointer from `lmsc_complete_*` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn lmsc_completion_free(completion: *mut LmscCompletion) {
    if !completion.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(completion.cast::<OwnedCompletion>()) })
        }));
    }
}
