//! The 2D occupancy grid of a completion, for C: what a node publishes as a `nav_msgs/OccupancyGrid`.
//! The rule (ground level, height band, obstacle and ground classes) is [`lmsc_runtime::nav`]'s, so C++
//! gets the cells the Rust library and the CLI compute.

use crate::args::{bytes, deref};
use crate::complete::LmscCompletion;
use crate::status::{guard, null, Failure};
use crate::LMSC_ERROR_INTERNAL;
use lmsc_runtime::grid::GridDims;
use lmsc_runtime::nav::{
    project, LabelView, OccupancyOptions, DEFAULT_GROUND_CLASSES, DEFAULT_OBSTACLE_CLASSES,
    KITTI_GROUND_Z,
};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// `LmscOccupancyGrid::data` value of a free cell (as `nav_msgs/OccupancyGrid`).
pub const LMSC_CELL_FREE: i8 = 0;
/// `LmscOccupancyGrid::data` value of an occupied cell.
pub const LMSC_CELL_OCCUPIED: i8 = 100;
/// `LmscOccupancyGrid::data` value of a cell the completion says nothing about.
pub const LMSC_CELL_UNKNOWN: i8 = -1;

/// How a completion becomes a 2D grid. Start from `lmsc_occupancy_options_default()`.
///
/// Per column: the ground level is the top of its lowest ground-class voxel, else `nominal_ground_z`;
/// occupied where an obstacle-class voxel overlaps the band `(band_min, band_max)` metres above it;
/// free where the column has a ground voxel and nothing but ground (or obstacles outside the band) in
/// the band; unknown otherwise (no ground voxel, or a class in neither list inside the band).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct LmscOccupancyOptions {
    /// `sizeof(LmscOccupancyOptions)`, set by `lmsc_occupancy_options_default`, read before any other
    /// field. This struct has had one layout; a later one will differ in size.
    pub struct_size: u32,
    /// Class ids (1..) that block; the defaults point to static storage. NULL only with 0 entries.
    pub obstacle_classes: *const u8,
    pub num_obstacle_classes: usize,
    /// Class ids (1..) that are ground. NULL only with 0 entries.
    pub ground_classes: *const u8,
    pub num_ground_classes: usize,
    /// The band, metres above the ground level; band_min < band_max.
    pub band_min: f32,
    pub band_max: f32,
    /// Grid-frame z of the ground where a column has no ground voxel (-1.73 for KITTI's mount); also the
    /// grid's origin z.
    pub nominal_ground_z: f32,
}

/// A 2D occupancy grid. Owned by the library: free with `lmsc_occupancy_grid_free`.
#[repr(C)]
#[derive(Debug)]
pub struct LmscOccupancyGrid {
    /// Cells along x (the completion's `dims[0]`).
    pub width: u32,
    /// Cells along y (`dims[1]`).
    pub height: u32,
    /// Edge of one cell, metres (the completion's voxel size).
    pub resolution: f32,
    /// Grid-frame position of cell (0, 0)'s minimum corner (z: the nominal ground); no rotation.
    pub origin: [f32; 3],
    /// `width * height` cells, `LMSC_CELL_*`, cell (i, j) at `j * width + i`: row 0 is the lowest y, as
    /// `nav_msgs/OccupancyGrid::data`.
    pub data: *const i8,
    pub num_cells: usize,
}

#[repr(C)]
struct OwnedGrid {
    public: LmscOccupancyGrid,
    data: Vec<i8>,
}

static OBSTACLES: [u8; DEFAULT_OBSTACLE_CLASSES.len()] = DEFAULT_OBSTACLE_CLASSES;
static GROUND: [u8; DEFAULT_GROUND_CLASSES.len()] = DEFAULT_GROUND_CLASSES;
/// A caller's class list longer than this is a wrong count, not a list (ids are bytes).
const MAX_CLASSES: usize = 256;

/// Default options: the SemanticKITTI obstacle classes (vehicles, person, riders, building, fence,
/// vegetation, trunk, pole, traffic-sign), ground classes (road, parking, sidewalk, other-ground,
/// terrain), a band from 0 to 2 m, the nominal ground 1.73 m below the sensor.
#[no_mangle]
pub extern "C" fn lmsc_occupancy_options_default() -> LmscOccupancyOptions {
    LmscOccupancyOptions {
        struct_size: std::mem::size_of::<LmscOccupancyOptions>() as u32,
        obstacle_classes: OBSTACLES.as_ptr(),
        num_obstacle_classes: OBSTACLES.len(),
        ground_classes: GROUND.as_ptr(),
        num_ground_classes: GROUND.len(),
        band_min: 0.0,
        band_max: 2.0,
        nominal_ground_z: KITTI_GROUND_Z,
    }
}

fn invalid(e: impl std::fmt::Display) -> Failure {
    Failure::invalid(e.to_string())
}

/// # Safety
/// As `lmsc_occupancy_grid`.
unsafe fn options(p: *const LmscOccupancyOptions) -> Result<OccupancyOptions, Failure> {
    let want = std::mem::size_of::<LmscOccupancyOptions>();
    if !p.is_aligned() {
        return Err(invalid("options is not aligned for its type"));
    }
    // SAFETY: non-null (the caller checked) and aligned; every layout starts with `uint32_t
    // struct_size`, the only field read before it says the struct is whole.
    let size = unsafe { p.cast::<u32>().read() } as usize;
    if size != want {
        return Err(invalid(format!(
            "options.struct_size is {size} but this library's LmscOccupancyOptions is {want} bytes: start from \
             lmsc_occupancy_options_default()"
        )));
    }
    // SAFETY: `struct_size` says the caller's struct has this layout.
    let o = unsafe { p.read() };
    let list = |p: *const u8, n: usize, name: &str| -> Result<Vec<u8>, Failure> {
        if n > MAX_CLASSES {
            return Err(invalid(format!(
                "options.num_{name} is {n}: a class list has at most {MAX_CLASSES} ids"
            )));
        }
        Ok(unsafe { bytes(p, n, &format!("options.{name}")) }?.to_vec())
    };
    Ok(OccupancyOptions {
        obstacle_classes: list(
            o.obstacle_classes,
            o.num_obstacle_classes,
            "obstacle_classes",
        )?,
        ground_classes: list(o.ground_classes, o.num_ground_classes, "ground_classes")?,
        band_min: o.band_min,
        band_max: o.band_max,
        nominal_ground_z: o.nominal_ground_z,
    })
}

/// Projects a completion to a 2D occupancy grid (the rule at `LmscOccupancyOptions`). `options` may be
/// NULL (the defaults). On success `*out` holds the grid (free with `lmsc_occupancy_grid_free`); on
/// failure NULL.
///
/// # Safety
/// `completion` comes from `lmsc_complete_*` and is not yet freed (or its `labels` points to
/// `num_labels` readable bytes); `options` is NULL or points to an `LmscOccupancyOptions` whose lists
/// hold the counts they claim; `out` points to writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn lmsc_occupancy_grid(
    completion: *const LmscCompletion,
    options: *const LmscOccupancyOptions,
    out: *mut *mut LmscOccupancyGrid,
) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        unsafe { out.write_unaligned(std::ptr::null_mut()) };
        let c = unsafe { deref(completion, "completion") }?;
        let opts = if options.is_null() {
            OccupancyOptions::default()
        } else {
            unsafe { self::options(options) }?
        };
        let [x, y, z] = c.dims.map(|d| d as usize);
        let labels = unsafe { bytes(c.labels, c.num_labels, "completion->labels") }?;
        let view = LabelView {
            dims: GridDims::new(x, y, z),
            voxel_size: c.voxel_size,
            origin: c.origin,
            labels,
        };
        let grid = project(view, &opts).map_err(|e| match e {
            lmsc_runtime::Error::InvalidInput(_) => invalid(e),
            e => Failure(LMSC_ERROR_INTERNAL, e.to_string()),
        })?;
        let owned = Box::new(OwnedGrid {
            public: LmscOccupancyGrid {
                // Both fit: they are the completion's u32 dims.
                width: grid.width as u32,
                height: grid.height as u32,
                resolution: grid.resolution,
                origin: grid.origin,
                data: grid.data.as_ptr(),
                num_cells: grid.data.len(),
            },
            data: grid.data,
        });
        // Moving the Vec into the box kept its heap buffer, so `data` above stays valid.
        unsafe { out.write_unaligned(Box::into_raw(owned).cast::<LmscOccupancyGrid>()) };
        Ok(())
    })
}

/// Frees a grid (NULL is ignored).
///
/// # Safety
/// `grid` is NULL or a pointer from `lmsc_occupancy_grid` not yet freed.
#[no_mangle]
pub unsafe extern "C" fn lmsc_occupancy_grid_free(grid: *mut LmscOccupancyGrid) {
    if !grid.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(grid.cast::<OwnedGrid>()) })
        }));
    }
}
