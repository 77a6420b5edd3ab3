//! SemanticKITTI grid geometry and the four output scales.
//!
//! Every array in this project is stored in the SemanticKITTI *file layout*: axes (x, y, z), C order,
//! linear index `x * Y * Z + y * Z + z`. Only the network internally uses other layouts.

use crate::error::{bail, invalid, Result};
use std::fmt;
use std::str::FromStr;

/// Voxel edge length in metres.
pub const VOXEL_SIZE: f32 = 0.2;
/// World coordinates (LiDAR frame) of the grid's minimum corner (v1.1 convention).
pub const GRID_ORIGIN: [f32; 3] = [0.0, -25.6, -2.0];
/// Number of training classes (0 = empty, 1..19 semantic).
pub const NUM_CLASSES: usize = 20;
/// Label value that is ignored in losses and metrics.
pub const IGNORE_LABEL: u8 = 255;

/// Grid extent in voxels along (x, y, z).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct GridDims {
    pub x: usize,
    pub y: usize,
    pub z: usize,
}

impl GridDims {
    /// The SemanticKITTI grid: 256 x 256 x 32 voxels of 0.2 m.
    pub const SEMANTIC_KITTI: GridDims = GridDims {
        x: 256,
        y: 256,
        z: 32,
    };

    pub const fn new(x: usize, y: usize, z: usize) -> Self {
        GridDims { x, y, z }
    }

    pub const fn len(&self) -> usize {
        self.x * self.y * self.z
    }

    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub const fn shape(&self) -> [usize; 3] {
        [self.x, self.y, self.z]
    }

    /// Linear index in file layout.
    #[inline]
    pub const fn index(&self, x: usize, y: usize, z: usize) -> usize {
        (x * self.y + y) * self.z + z
    }

    /// Dimensions at a coarser scale; errors unless every axis divides evenly.
    pub fn at(&self, scale: Scale) -> Result<GridDims> {
        let f = scale.factor();
        if !self.x.is_multiple_of(f) || !self.y.is_multiple_of(f) || !self.z.is_multiple_of(f) {
            bail!(invalid!(
                "grid {self} is not divisible by {f} (scale {scale})"
            ));
        }
        Ok(GridDims::new(self.x / f, self.y / f, self.z / f))
    }

    /// Checks that all four scales exist (every axis divisible by 8).
    pub fn validate(&self) -> Result<()> {
        if self.is_empty() {
            bail!(invalid!("grid {self} is empty"));
        }
        self.at(Scale::S1_8).map(|_| ())
    }
}

/// Checks that an occupancy grid holds only 0 and 1: a bit-packed or 0/255 grid would otherwise run and
/// come out as nonsense. One home for the check the engine, the file loaders and the C API make.
pub fn ensure_binary(values: &[u8]) -> Result<()> {
    // A max-fold vectorizes; a short-circuiting search over 2 M voxels costs milliseconds.
    let max = values.iter().fold(0u8, |m, &v| m.max(v));
    if max > 1 {
        bail!(invalid!(
            "occupancy values must be 0 or 1, found {max}: pass one byte per voxel (unpacked, not bit-packed)"
        ));
    }
    Ok(())
}

impl fmt::Display for GridDims {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}x{}", self.x, self.y, self.z)
    }
}

impl FromStr for GridDims {
    type Err = crate::Error;
    /// Parses "256x256x32" or "256,256,32".
    fn from_str(s: &str) -> Result<Self> {
        let parts: Vec<&str> = s.split(['x', ',']).map(str::trim).collect();
        let dims: Vec<usize> = parts
            .iter()
            .map(|p| p.parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|_| invalid!("grid dims {s:?}: expected three integers like 256x256x32"))?;
        match dims[..] {
            [x, y, z] => Ok(GridDims::new(x, y, z)),
            _ => bail!(invalid!(
                "grid dims {s:?}: expected three integers like 256x256x32"
            )),
        }
    }
}

/// An output scale of the network: 1:1, 1:2, 1:4 or 1:8 of the input grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Scale {
    S1_1,
    S1_2,
    S1_4,
    S1_8,
}

impl Scale {
    /// Finest first.
    pub const ALL: [Scale; 4] = [Scale::S1_1, Scale::S1_2, Scale::S1_4, Scale::S1_8];

    pub const fn factor(self) -> usize {
        match self {
            Scale::S1_1 => 1,
            Scale::S1_2 => 2,
            Scale::S1_4 => 4,
            Scale::S1_8 => 8,
        }
    }

    /// The name used in files and flags: "1_1", "1_2", "1_4", "1_8".
    pub const fn name(self) -> &'static str {
        match self {
            Scale::S1_1 => "1_1",
            Scale::S1_2 => "1_2",
            Scale::S1_4 => "1_4",
            Scale::S1_8 => "1_8",
        }
    }

    pub fn from_factor(f: usize) -> Result<Scale> {
        Scale::ALL
            .into_iter()
            .find(|s| s.factor() == f)
            .ok_or_else(|| invalid!("no scale 1:{f}; expected 1, 2, 4 or 8"))
    }
}

impl fmt::Display for Scale {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Scale {
    type Err = crate::Error;
    /// Accepts "1_4", "1:4", "4".
    fn from_str(s: &str) -> Result<Self> {
        let t = s.trim();
        let f = t
            .strip_prefix("1_")
            .or_else(|| t.strip_prefix("1:"))
            .unwrap_or(t);
        match f.parse::<usize>() {
            Ok(f) => Scale::from_factor(f),
            Err(_) => bail!(invalid!("scale {s:?}: expected one of 1_1, 1_2, 1_4, 1_8")),
        }
    }
}

/// As its name ("1_4"), the spelling of files and flags.
impl serde::Serialize for Scale {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for Scale {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_parse_and_divide() {
        assert_eq!("1_4".parse::<Scale>().unwrap(), Scale::S1_4);
        assert_eq!("1:8".parse::<Scale>().unwrap(), Scale::S1_8);
        assert!("1_3".parse::<Scale>().is_err());
        let g = GridDims::SEMANTIC_KITTI;
        assert_eq!(g.at(Scale::S1_8).unwrap(), GridDims::new(32, 32, 4));
        assert!(GridDims::new(12, 16, 16).validate().is_err());
        assert_eq!(g.index(1, 2, 3), 256 * 32 + 2 * 32 + 3);
        assert_eq!("256x256x32".parse::<GridDims>().unwrap(), g);
    }
}
