//! SemanticKITTI label spaces: raw ids (0..259, in `.label` files and predictions) and the 20 training
//! classes (0 = empty, 1..19 semantic, 255 = ignore), with the exact LUT the official evaluation uses.

use crate::error::{bail, invalid, Result};
use crate::grid::{IGNORE_LABEL, NUM_CLASSES};

/// Training class names, indexed by class id (0 = empty).
pub const CLASS_NAMES: [&str; NUM_CLASSES] = [
    "empty",
    "car",
    "bicycle",
    "motorcycle",
    "truck",
    "other-vehicle",
    "person",
    "bicyclist",
    "motorcyclist",
    "road",
    "parking",
    "sidewalk",
    "other-ground",
    "building",
    "fence",
    "vegetation",
    "trunk",
    "terrain",
    "pole",
    "traffic-sign",
];

/// RGB colour per training class (LMSCNet's colormap; empty is black).
pub const CLASS_COLORS: [[u8; 3]; NUM_CLASSES] = [
    [0, 0, 0],
    [100, 150, 245],
    [100, 230, 245],
    [30, 60, 150],
    [80, 30, 180],
    [100, 80, 250],
    [255, 30, 30],
    [255, 40, 200],
    [150, 30, 90],
    [255, 0, 255],
    [255, 150, 255],
    [75, 0, 75],
    [175, 0, 75],
    [255, 200, 0],
    [255, 120, 50],
    [0, 175, 0],
    [135, 60, 0],
    [150, 240, 80],
    [255, 240, 150],
    [255, 0, 0],
];

/// `learning_map` of `config/semantic-kitti.yaml` (raw id -> class; 0 entries become ignore in the LUT).
const LEARNING_MAP: [(u16, u8); 34] = [
    (0, 0),
    (1, 0),
    (10, 1),
    (11, 2),
    (13, 5),
    (15, 3),
    (16, 5),
    (18, 4),
    (20, 5),
    (30, 6),
    (31, 7),
    (32, 8),
    (40, 9),
    (44, 10),
    (48, 11),
    (49, 12),
    (50, 13),
    (51, 14),
    (52, 0),
    (60, 9),
    (70, 15),
    (71, 16),
    (72, 17),
    (80, 18),
    (81, 19),
    (99, 0),
    (252, 1),
    (253, 7),
    (254, 6),
    (255, 8),
    (256, 5),
    (257, 5),
    (258, 4),
    (259, 5),
];

/// LUT size of the reference: max(learning_map keys) + 100.
pub const LUT_SIZE: usize = 359;

/// Raw id -> training class, as `get_remap_lut`: every 0-mapped or unused slot is ignore, except raw 0 (empty).
pub static LEARNING_LUT: [u8; LUT_SIZE] = build_lut();

const fn build_lut() -> [u8; LUT_SIZE] {
    let mut lut = [IGNORE_LABEL; LUT_SIZE];
    let mut i = 0;
    while i < LEARNING_MAP.len() {
        let (raw, class) = LEARNING_MAP[i];
        if class != 0 {
            lut[raw as usize] = class;
        }
        i += 1;
    }
    lut[0] = 0;
    lut
}

/// Training class -> raw id, for writing predictions the official evaluation accepts.
pub const INVERSE_LEARNING_MAP: [u16; NUM_CLASSES] = [
    0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81,
];

/// Raw SemanticKITTI id -> training class (0..19) or 255; ids outside the LUT are ignore.
#[inline]
pub fn remap(raw: u16) -> u8 {
    match LEARNING_LUT.get(raw as usize) {
        Some(&c) => c,
        None => IGNORE_LABEL,
    }
}

/// [`remap`] over a whole grid.
pub fn remap_slice(raw: &[u16]) -> Vec<u8> {
    raw.iter().map(|&r| remap(r)).collect()
}

/// Training classes -> raw ids. Ignore (255) or any id >= 20 has no raw id and is an error.
pub fn to_raw(classes: &[u8]) -> Result<Vec<u16>> {
    let mut out = Vec::with_capacity(classes.len());
    for (i, &c) in classes.iter().enumerate() {
        match INVERSE_LEARNING_MAP.get(c as usize) {
            Some(&raw) => out.push(raw),
            None => bail!(invalid!(
                "voxel {i} holds class {c}, which has no raw SemanticKITTI id (expected 0..{}); \
                 predictions must be argmax class ids",
                NUM_CLASSES - 1
            )),
        }
    }
    Ok(out)
}

/// Name of a training class, or "ignore"/"invalid" for anything else.
pub fn class_name(class: u8) -> &'static str {
    match CLASS_NAMES.get(class as usize) {
        Some(n) => n,
        None if class == IGNORE_LABEL => "ignore",
        None => "invalid",
    }
}

/// SemanticKITTI voxel counts per training class (lmscnet.md section 3): the basis of the loss weights
/// and the reference histogram that dataset statistics compare against.
pub const VOXEL_COUNTS: [f64; NUM_CLASSES] = [
    5.41773033e+09,
    1.57835390e+07,
    1.25136000e+05,
    1.18809000e+05,
    6.46799000e+05,
    8.21951000e+05,
    2.62978000e+05,
    2.83696000e+05,
    2.04750000e+05,
    6.16887030e+07,
    4.50296100e+06,
    4.48836500e+07,
    2.26992300e+06,
    5.68402180e+07,
    1.57196520e+07,
    1.58442623e+08,
    2.06162300e+06,
    3.69705220e+07,
    1.15198800e+06,
    3.34146000e+05,
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lut_matches_reference() {
        assert_eq!(remap(0), 0);
        assert_eq!(remap(1), 255);
        assert_eq!(remap(10), 1);
        assert_eq!(remap(52), 255);
        assert_eq!(remap(60), 9);
        assert_eq!(remap(99), 255);
        assert_eq!(remap(252), 1);
        assert_eq!(remap(259), 5);
        assert_eq!(remap(2), 255);
        assert_eq!(remap(358), 255);
        assert_eq!(remap(400), 255);
        assert_eq!(remap(u16::MAX), 255);
        // Only raw 0 maps to empty.
        assert_eq!(LEARNING_LUT.iter().filter(|&&c| c == 0).count(), 1);
        // The 30 keys with a non-zero class are the only semantic slots.
        assert_eq!(
            LEARNING_LUT.iter().filter(|&&c| c != 0 && c != 255).count(),
            30
        );
    }

    #[test]
    fn inverse_round_trips() {
        for c in 0..NUM_CLASSES as u8 {
            assert_eq!(remap(INVERSE_LEARNING_MAP[c as usize]), c);
        }
        assert_eq!(INVERSE_LEARNING_MAP[1], 10);
        assert_eq!(INVERSE_LEARNING_MAP[19], 81);
        assert_eq!(to_raw(&[0, 1, 19]).unwrap(), vec![0, 10, 81]);
        let err = format!("{:#}", to_raw(&[3, 255]).unwrap_err());
        assert!(err.contains("voxel 1") && err.contains("255"), "{err}");
        assert!(to_raw(&[20]).is_err());
        assert_eq!(remap_slice(&[0, 10, 52, 400]), vec![0, 1, 255, 255]);
    }

    #[test]
    fn names_and_colors() {
        assert_eq!(CLASS_NAMES[19], "traffic-sign");
        assert_eq!(class_name(255), "ignore");
        assert_eq!(CLASS_COLORS[0], [0, 0, 0]);
        assert_eq!(CLASS_COLORS[9], [255, 0, 255]);
    }
}
