//! ROS map_server's map format: `FRAME.pgm` (binary P5 greyscale) beside `FRAME.yaml`, as `map_saver`
//! writes them and `map_server` (ROS 1 and Nav2) loads them.
//!
//! The image holds map_saver's trinary values: occupied black (0), free white (254), unknown grey (205);
//! image row 0 is the top of the map, the highest y, so row `height - 1 - j` holds grid row j. The YAML:
//!
//! ```text
//! image: FRAME.pgm            (relative to the YAML's folder)
//! resolution: 0.2             (metres per cell)
//! origin: [0.0, -25.6, 0.0]   (x, y of the lower-left cell's corner, yaw)
//! negate: 0
//! occupied_thresh: 0.65
//! free_thresh: 0.196
//! mode: trinary
//! ```
//!
//! map_server reads a pixel as p = (255 - v) / 255 (negate 0): occupied when p > occupied_thresh, free
//! when p < free_thresh, unknown between; 205 gives 0.196078, just above free_thresh. [`read`] applies
//! the same rule, so it decodes any trinary map, not only ours. The format has no height: the grid's
//! origin z is not stored and reads back as 0.

use super::{occupancy_grid, OccupancyGrid, OccupancyOptions, FREE, OCCUPIED, UNKNOWN};
use crate::embed::SceneCompletion;
use crate::error::{bail, ensure, invalid, unsupported};
use crate::fsutil::write_atomic;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// map_saver's pixel values.
pub const PIXEL_OCCUPIED: u8 = 0;
pub const PIXEL_FREE: u8 = 254;
pub const PIXEL_UNKNOWN: u8 = 205;

/// The largest image [`read`] accepts, in cells (a 16k x 16k map).
const MAX_CELLS: usize = 1 << 28;

/// The two files of a map: the YAML path given, the image beside it with the extension `.pgm`.
pub fn paths(yaml: &Path) -> Result<(PathBuf, PathBuf)> {
    ensure!(
        yaml.file_name().is_some() && yaml.extension().is_none_or(|e| e != "pgm"),
        invalid!(
            "{}: name the map's YAML file (e.g. 000000.yaml); the image is written beside it as .pgm",
            yaml.display()
        )
    );
    Ok((yaml.to_path_buf(), yaml.with_extension("pgm")))
}

/// Projects `c` ([`super::occupancy_grid`]) and writes the map as `yaml` plus the `.pgm` beside it.
pub fn write_occupancy(c: &SceneCompletion, options: &OccupancyOptions, yaml: &Path) -> Result<()> {
    write(&occupancy_grid(c, options)?, yaml)
}

/// Writes `grid` as `yaml` plus the `.pgm` beside it, each atomically, the image first: a reader that
/// finds the YAML finds its image whole.
pub fn write(grid: &OccupancyGrid, yaml: &Path) -> Result<()> {
    let (yaml, pgm) = paths(yaml)?;
    let (image, text) = encode(grid, &pgm)?;
    write_atomic(&pgm, &image)?;
    write_atomic(&yaml, text.as_bytes())
}

/// The image bytes and the YAML text of `grid`, whose image will be at `pgm`.
pub fn encode(grid: &OccupancyGrid, pgm: &Path) -> Result<(Vec<u8>, String)> {
    let (w, h) = (grid.width, grid.height);
    ensure!(
        w > 0 && h > 0 && w.checked_mul(h) == Some(grid.data.len()),
        invalid!(
            "occupancy grid {w}x{h} holds {} cells: width times height must match",
            grid.data.len()
        )
    );
    ensure!(
        grid.resolution.is_finite() && grid.resolution > 0.0,
        invalid!(
            "occupancy grid resolution {} m is not a positive length",
            grid.resolution
        )
    );
    let header = format!(
        "P5\n# CREATOR: lmsc-runtime {:?} m/pix\n{w} {h}\n255\n",
        grid.resolution
    );
    let mut image = Vec::with_capacity(header.len() + w * h);
    image.extend_from_slice(header.as_bytes());
    for row in grid.data.chunks_exact(w).rev() {
        image.extend(row.iter().map(|&v| match v {
            FREE => PIXEL_FREE,
            OCCUPIED => PIXEL_OCCUPIED,
            _ => PIXEL_UNKNOWN,
        }));
    }
    let name = pgm
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    ensure!(
        !name.is_empty() && !name.contains(['\n', '"', '\\']),
        invalid!("image name {name:?} cannot be written into the map's YAML")
    );
    let text = format!(
        "image: \"{name}\"\nresolution: {:?}\norigin: [{:?}, {:?}, 0.0]\nnegate: 0\n\
         occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n",
        grid.resolution, grid.origin[0], grid.origin[1]
    );
    Ok((image, text))
}

/// Reads a map_server map (its YAML, the image it names) back into a grid, with map_server's trinary
/// rule. Only what map_saver writes is supported: binary P5 with maxval 255, yaw 0, mode trinary.
pub fn read(yaml: &Path) -> Result<OccupancyGrid> {
    let text = std::fs::read_to_string(yaml)
        .map_err(|e| Error::io(format!("cannot read the map {}", yaml.display()), e))?;
    let y = Yaml::parse(&text).map_err(|e| e.context(yaml.display()))?;
    let image = y.get("image")?;
    let image_path = yaml.parent().unwrap_or(Path::new(".")).join(image);
    let resolution: f32 = y.number("resolution")?;
    let origin = y.list("origin")?;
    ensure!(
        origin.len() == 3,
        invalid!(
            "{}: origin must be [x, y, yaw], not {origin:?}",
            yaml.display()
        )
    );
    ensure!(
        origin[2] == 0.0,
        unsupported!(
            "{}: yaw {} rad; only maps aligned with their frame (yaw 0) can be read",
            yaml.display(),
            origin[2]
        )
    );
    let negate: u8 = y.number("negate")?;
    let occupied: f64 = y.number("occupied_thresh")?;
    let free: f64 = y.number("free_thresh")?;
    if let Ok(mode) = y.get("mode") {
        ensure!(
            mode == "trinary",
            unsupported!(
                "{}: mode {mode}; only trinary maps can be read",
                yaml.display()
            )
        );
    }
    let bytes = std::fs::read(&image_path).map_err(|e| {
        Error::io(
            format!(
                "cannot read the map image {} (named by {})",
                image_path.display(),
                yaml.display()
            ),
            e,
        )
    })?;
    let (w, h, pixels) = parse_pgm(&bytes).map_err(|e| e.context(image_path.display()))?;
    let mut data = Vec::with_capacity(w * h);
    for row in pixels.chunks_exact(w).rev() {
        data.extend(row.iter().map(|&v| {
            let dark = if negate != 0 { v } else { 255 - v };
            let p = dark as f64 / 255.0;
            if p > occupied {
                OCCUPIED
            } else if p < free {
                FREE
            } else {
                UNKNOWN
            }
        }));
    }
    Ok(OccupancyGrid {
        width: w,
        height: h,
        resolution,
        origin: [origin[0] as f32, origin[1] as f32, 0.0],
        data,
    })
}

/// Width, height and pixels of a binary PGM (P5) with maxval 255; `#` comments allowed in the header.
fn parse_pgm(b: &[u8]) -> Result<(usize, usize, &[u8])> {
    ensure!(
        b.starts_with(b"P5"),
        invalid!("not a binary PGM image (it does not start with P5)")
    );
    let mut at = 2;
    let mut fields = [0usize; 3];
    for f in &mut fields {
        loop {
            match b.get(at) {
                Some(c) if c.is_ascii_whitespace() => at += 1,
                Some(b'#') => {
                    while b.get(at).is_some_and(|&c| c != b'\n') {
                        at += 1;
                    }
                }
                _ => break,
            }
        }
        let start = at;
        while b.get(at).is_some_and(u8::is_ascii_digit) {
            at += 1;
        }
        *f = std::str::from_utf8(&b[start..at])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| invalid!("PGM header: expected width, height and maxval"))?;
    }
    let [w, h, maxval] = fields;
    ensure!(
        maxval == 255,
        unsupported!("PGM maxval {maxval}; map images have maxval 255")
    );
    ensure!(
        b.get(at).is_some_and(u8::is_ascii_whitespace),
        invalid!("PGM header: no whitespace after maxval")
    );
    at += 1;
    let n = w.checked_mul(h).filter(|&n| n > 0 && n <= MAX_CELLS);
    let Some(n) = n else {
        bail!(invalid!(
            "PGM size {w}x{h}: expected 1 to {MAX_CELLS} pixels"
        ))
    };
    ensure!(
        b.len() - at == n,
        invalid!(
            "PGM {w}x{h} needs {n} pixel bytes but holds {}",
            b.len() - at
        )
    );
    Ok((w, h, &b[at..]))
}

/// The flat `key: value` YAML map_server's files use (no nesting beyond one `[..]` list).
struct Yaml(Vec<(String, String)>);

impl Yaml {
    fn parse(text: &str) -> Result<Yaml> {
        let mut out = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split(" #").next().unwrap_or("").trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let Some((k, v)) = line.split_once(':') else {
                bail!(invalid!(
                    "line {}: expected `key: value`, found {line:?}",
                    n + 1
                ))
            };
            let v = v.trim();
            let v = v
                .strip_prefix('"')
                .and_then(|v| v.strip_suffix('"'))
                .or_else(|| v.strip_prefix('\'').and_then(|v| v.strip_suffix('\'')))
                .unwrap_or(v);
            out.push((k.trim().to_string(), v.to_string()));
        }
        Ok(Yaml(out))
    }

    fn get(&self, key: &str) -> Result<&str> {
        self.0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
            .ok_or_else(|| invalid!("the map's YAML has no `{key}`"))
    }

    fn number<T: std::str::FromStr>(&self, key: &str) -> Result<T> {
        let v = self.get(key)?;
        v.parse()
            .map_err(|_| invalid!("the map's `{key}` is {v:?}, not a number of the expected kind"))
    }

    fn list(&self, key: &str) -> Result<Vec<f64>> {
        let v = self.get(key)?;
        let inner = v
            .strip_prefix('[')
            .and_then(|v| v.strip_suffix(']'))
            .ok_or_else(|| invalid!("the map's `{key}` is {v:?}, not a [..] list"))?;
        inner
            .split(',')
            .map(|x| {
                x.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| invalid!("the map's `{key}` holds {x:?}, not a number"))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> OccupancyGrid {
        // 3 x 2: the lowest row free, occupied, unknown; the top row unknown, free, occupied.
        OccupancyGrid {
            width: 3,
            height: 2,
            resolution: 0.2,
            origin: [0.0, -25.6, -1.73],
            data: vec![FREE, OCCUPIED, UNKNOWN, UNKNOWN, FREE, OCCUPIED],
        }
    }

    #[test]
    fn the_pair_is_map_savers_format_and_reads_back_to_the_same_grid() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = dir.path().join("000000.yaml");
        let g = sample();
        write(&g, &yaml).unwrap();
        let text = std::fs::read_to_string(&yaml).unwrap();
        assert_eq!(
            text,
            "image: \"000000.pgm\"\nresolution: 0.2\norigin: [0.0, -25.6, 0.0]\nnegate: 0\n\
             occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
        );
        let img = std::fs::read(dir.path().join("000000.pgm")).unwrap();
        assert!(img.starts_with(b"P5\n"), "{img:?}");
        // Image row 0 is the top (highest y): unknown, free, occupied; then the lowest row.
        assert_eq!(&img[img.len() - 6..], &[205, 254, 0, 254, 0, 205]);
        let back = read(&yaml).unwrap();
        assert_eq!(
            back,
            OccupancyGrid {
                origin: [0.0, -25.6, 0.0],
                ..g
            }
        );
        // Nothing else (no temporary files) in the folder.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn the_reader_applies_map_servers_thresholds_and_negate() {
        let dir = tempfile::tempdir().unwrap();
        // Greys map_saver never writes: 100 is unknown (p 0.608), 40 occupied (p 0.843), 220 free
        // (p 0.137); negated, 40 is free (p 0.157) and 220 occupied (p 0.863).
        std::fs::write(
            dir.path().join("m.pgm"),
            b"P5 # a comment\n3 1\n255\n\x64\x28\xdc",
        )
        .unwrap();
        let yaml = dir.path().join("m.yaml");
        std::fs::write(
            &yaml,
            "image: m.pgm\nresolution: 0.05\norigin: [-1.5, 2.0, 0.0]  # lower left\nnegate: 0\n\
             occupied_thresh: 0.65\nfree_thresh: 0.196\n",
        )
        .unwrap();
        let g = read(&yaml).unwrap();
        assert_eq!(g.data, vec![UNKNOWN, OCCUPIED, FREE]);
        assert_eq!((g.resolution, g.origin), (0.05, [-1.5, 2.0, 0.0]));
        let text = std::fs::read_to_string(&yaml)
            .unwrap()
            .replace("negate: 0", "negate: 1");
        std::fs::write(&yaml, text).unwrap();
        assert_eq!(read(&yaml).unwrap().data, vec![UNKNOWN, FREE, OCCUPIED]);
    }

    #[test]
    fn broken_maps_are_refused_with_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = dir.path().join("m.yaml");
        let good = "image: m.pgm\nresolution: 0.2\norigin: [0, 0, 0]\nnegate: 0\n\
                    occupied_thresh: 0.65\nfree_thresh: 0.196\n";
        let err = |yaml_text: &str, pgm: &[u8]| {
            std::fs::write(&yaml, yaml_text).unwrap();
            std::fs::write(dir.path().join("m.pgm"), pgm).unwrap();
            read(&yaml).unwrap_err().to_string()
        };
        assert!(err(good, b"P2\n1 1\n255\n0").contains("P5"));
        assert!(err(good, b"P5\n2 2\n255\n\0\0\0").contains("needs 4 pixel bytes but holds 3"));
        assert!(err(good, b"P5\n1 1\n65535\n\0\0").contains("maxval 65535"));
        assert!(err(good, b"P5\n99999999 99999999\n255\n\0").contains("expected 1 to"));
        assert!(err(good, b"P5\n1\n").contains("width, height and maxval"));
        let one = b"P5\n1 1\n255\n\0";
        assert!(err(&good.replace("[0, 0, 0]", "[0, 0, 1.5]"), one).contains("yaw 1.5"));
        assert!(err(&good.replace("[0, 0, 0]", "[0, 0]"), one).contains("[x, y, yaw]"));
        assert!(err(&good.replace("0.2", "fast"), one).contains("`resolution`"));
        assert!(err(&good.replace("image: m.pgm\n", ""), one).contains("no `image`"));
        assert!(err(&format!("{good}mode: scale\n"), one).contains("mode scale"));
        assert!(err(&good.replace("m.pgm", "nope.pgm"), one).contains("cannot read the map image"));
        assert!(paths(Path::new("a.pgm")).is_err());
        let bad = OccupancyGrid {
            data: vec![FREE],
            ..sample()
        };
        assert!(write(&bad, &yaml)
            .unwrap_err()
            .to_string()
            .contains("3x2 holds 1 cells"));
    }
}
