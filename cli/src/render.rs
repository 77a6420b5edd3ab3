//! Pictures of a completion for people: a bird's-eye-view PNG (input beside prediction) and a coloured
//! point cloud of the predicted voxels (PLY, opens in MeshLab/CloudCompare/Open3D).
//!
//! The BEV looks down the z axis with x (forward) pointing up the image and y (left) pointing left, so the
//! picture matches what the car sees. Both panels are scaled up to the same on-screen size whatever the
//! output scale, so a 1:8 prediction sits beside its 1:1 input.

use anyhow::{ensure, Result};
use embedded_graphics::mono_font::{ascii::FONT_6X10, MonoTextStyle};
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::*;
use embedded_graphics::text::{Baseline, Text};
use lmsc_runtime::fsutil::write_atomic_with;
use lmsc_runtime::grid::IGNORE_LABEL;
use ndarray::ArrayView3;
use std::convert::Infallible;
use std::io::Write;
use std::path::Path;

/// Panels are scaled up by an integer factor until their long side reaches at least this many pixels.
pub const PANEL_PIXELS: usize = 512;
/// Pixels between the input and prediction panels.
const GAP: usize = 8;
const BACKGROUND: [u8; 3] = [24, 24, 28];
const GAP_COLOR: [u8; 3] = [255, 255, 255];

/// An 8-bit RGB image, row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A `width` x `height` image filled with `fill`; it is an embedded-graphics `DrawTarget`.
    pub fn new(width: usize, height: usize, fill: [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&fill);
        }
        RgbImage {
            width,
            height,
            data,
        }
    }

    /// The colour at (`col`, `row`), `None` outside the image.
    pub fn pixel(&self, col: usize, row: usize) -> Option<[u8; 3]> {
        if col >= self.width || row >= self.height {
            return None;
        }
        let i = (row * self.width + col) * 3;
        self.data.get(i..i + 3).map(|p| [p[0], p[1], p[2]])
    }

    fn fill_rect(&mut self, col: usize, row: usize, w: usize, h: usize, c: [u8; 3]) {
        for r in row..row + h {
            let start = (r * self.width + col) * 3;
            for px in self.data[start..start + w * 3].chunks_exact_mut(3) {
                px.copy_from_slice(&c);
            }
        }
    }

    /// The image as 8-bit RGB PNG bytes.
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Writes the image as an 8-bit RGB PNG, atomically.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        Ok(write_atomic_with(path, |out| self.encode_into(out))?)
    }

    /// PNG encoding fails only when writing fails (the sizes are checked first), so its errors are
    /// the library's I/O errors, as `write_atomic_with` wants them.
    fn encode_into<W: std::io::Write>(&self, out: W) -> lmsc_runtime::Result<()> {
        let io = |what: &str, e: png::EncodingError| {
            lmsc_runtime::Error::io(what, std::io::Error::other(e.to_string()))
        };
        let too_big = |_| {
            lmsc_runtime::Error::InvalidInput(format!(
                "a {} x {} image is too large for a PNG",
                self.width, self.height
            ))
        };
        let (w, h) = (
            u32::try_from(self.width).map_err(too_big)?,
            u32::try_from(self.height).map_err(too_big)?,
        );
        let mut enc = png::Encoder::new(out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc
            .write_header()
            .map_err(|e| io("writing the PNG header", e))?;
        writer
            .write_image_data(&self.data)
            .map_err(|e| io("writing the PNG pixels", e))?;
        writer.finish().map_err(|e| io("finishing the PNG", e))?;
        Ok(())
    }
}

/// The integer zoom that brings a `nx` x `ny` panel to about [`PANEL_PIXELS`].
fn zoom(nx: usize, ny: usize) -> usize {
    (PANEL_PIXELS / nx.max(ny).max(1)).max(1)
}

/// Draws one BEV panel: `column(x, y)` returns the colour of a column or `None` for background.
fn draw_panel(
    img: &mut RgbImage,
    left: usize,
    nx: usize,
    ny: usize,
    k: usize,
    column: impl Fn(usize, usize) -> Option<[u8; 3]>,
) {
    for x in 0..nx {
        for y in 0..ny {
            if let Some(c) = column(x, y) {
                // Forward (x) is up, left (y) is left.
                img.fill_rect(left + (ny - 1 - y) * k, (nx - 1 - x) * k, k, k, c);
            }
        }
    }
}

/// The highest z of a column whose value passes `keep`.
fn top(
    grid: &ArrayView3<'_, u8>,
    x: usize,
    y: usize,
    keep: impl Fn(u8) -> bool,
) -> Option<(usize, u8)> {
    let nz = grid.shape()[2];
    (0..nz)
        .rev()
        .map(|z| (z, grid[[x, y, z]]))
        .find(|&(_, v)| keep(v))
}

/// The bird's-eye view: the input occupancy (grey, brighter = higher) on the left, the prediction (top-most
/// non-empty class per column in its class colour) on the right, both at the same size on screen.
pub fn bev_image(
    occupancy: ArrayView3<'_, u8>,
    labels: ArrayView3<'_, u8>,
    colors: &[[u8; 3]],
) -> Result<RgbImage> {
    let (ox, oy, oz) = occupancy.dim();
    let (lx, ly, _) = labels.dim();
    ensure!(
        lx > 0 && ly > 0 && ox % lx == 0 && oy % ly == 0 && ox / lx == oy / ly,
        "cannot draw a {lx}x{ly} prediction beside a {ox}x{oy} input: not the same area at an integer scale"
    );
    let ki = zoom(ox, oy);
    let kl = ki * ox / lx;
    let (pw, ph) = (oy * ki, ox * ki);
    let mut img = RgbImage::new(2 * pw + GAP, ph, BACKGROUND);
    img.fill_rect(pw, 0, GAP, ph, GAP_COLOR);
    draw_panel(&mut img, 0, ox, oy, ki, |x, y| {
        top(&occupancy, x, y, |v| v != 0).map(|(z, _)| {
            let g = (90 + 165 * (z + 1) / oz.max(1)) as u8;
            [g, g, g]
        })
    });
    draw_panel(&mut img, pw + GAP, lx, ly, kl, |x, y| {
        top(&labels, x, y, |v| v != 0 && v != IGNORE_LABEL)
            .map(|(_, c)| colors.get(c as usize).copied().unwrap_or([255, 255, 255]))
    });
    Ok(img)
}

/// So embedded-graphics can draw text on an image; pixels outside it are dropped.
impl OriginDimensions for RgbImage {
    fn size(&self) -> Size {
        Size::new(self.width as u32, self.height as u32)
    }
}

impl DrawTarget for RgbImage {
    type Color = Rgb888;
    type Error = Infallible;
    fn draw_iter<I: IntoIterator<Item = Pixel<Rgb888>>>(
        &mut self,
        pixels: I,
    ) -> Result<(), Infallible> {
        for Pixel(p, c) in pixels {
            if p.x >= 0 && p.y >= 0 && (p.x as usize) < self.width && (p.y as usize) < self.height {
                let i = 3 * (p.y as usize * self.width + p.x as usize);
                self.data[i..i + 3].copy_from_slice(&[c.r(), c.g(), c.b()]);
            }
        }
        Ok(())
    }
}

/// What the legend under a bird's-eye view names: the class of each colour, and the input voxel size
/// for the metre scale.
#[derive(Clone, Copy, Debug)]
pub struct Legend<'a> {
    pub class_names: &'a [String],
    /// Edge of one input voxel, metres.
    pub voxel_size: f32,
}

/// Legend geometry: swatch side, row height and margins, in pixels.
const SWATCH: usize = 10;
const ROW: usize = 16;
const MARGIN: usize = 8;
const TEXT: [u8; 3] = [235, 235, 235];

/// [`bev_image`] with a strip below it, so a reader can tell the classes apart without the source: a
/// 10 m scale bar, then a colour swatch and name for each class the prediction holds (only those).
pub fn bev_image_with_legend(
    occupancy: ArrayView3<'_, u8>,
    labels: ArrayView3<'_, u8>,
    colors: &[[u8; 3]],
    legend: &Legend<'_>,
) -> Result<RgbImage> {
    let bev = bev_image(occupancy, labels, colors)?;
    let mut present = [false; 256];
    for &c in labels.iter() {
        present[c as usize] = true;
    }
    let classes: Vec<usize> = (1..256)
        .filter(|&c| present[c] && c != IGNORE_LABEL as usize)
        .collect();
    let char_w = FONT_6X10.character_size.width as usize;
    let name = |c: usize| {
        legend
            .class_names
            .get(c)
            .cloned()
            .unwrap_or_else(|| format!("class {c}"))
    };
    // Lay the entries out in rows that fit the image width; the scale bar takes the first slot.
    let bar_metres = 10.0f32;
    let ki = zoom(occupancy.dim().0, occupancy.dim().1);
    let bar_px = ((bar_metres / legend.voxel_size.max(1e-6)) * ki as f32).round() as usize;
    let bar_px = bar_px.clamp(1, bev.width.saturating_sub(2 * MARGIN).max(1));
    let bar_label = format!("{bar_metres:.0} m");
    let mut slots = vec![(bar_px + 6 + bar_label.len() * char_w, None)];
    slots.extend(
        classes
            .iter()
            .map(|&c| (SWATCH + 4 + name(c).len() * char_w, Some(c))),
    );
    let mut placed = Vec::with_capacity(slots.len());
    let (mut col, mut row) = (MARGIN, 0usize);
    for (w, what) in slots {
        if col > MARGIN && col + w > bev.width.saturating_sub(MARGIN) {
            col = MARGIN;
            row += 1;
        }
        placed.push((col, row, what));
        col += w + 3 * MARGIN;
    }
    let strip = MARGIN + (row + 1) * ROW;
    let mut img = RgbImage::new(bev.width, bev.height + strip, BACKGROUND);
    img.data[..bev.data.len()].copy_from_slice(&bev.data);
    let text = MonoTextStyle::new(&FONT_6X10, Rgb888::new(TEXT[0], TEXT[1], TEXT[2]));
    for (col, row, what) in placed {
        let top = bev.height + MARGIN + row * ROW;
        let (label, label_col) = match what {
            None => {
                img.fill_rect(col, top + SWATCH / 2 - 1, bar_px, 2, TEXT);
                img.fill_rect(col, top, 1, SWATCH, TEXT);
                img.fill_rect(col + bar_px - 1, top, 1, SWATCH, TEXT);
                (bar_label.clone(), col + bar_px + 6)
            }
            Some(c) => {
                let color = colors.get(c).copied().unwrap_or([255, 255, 255]);
                img.fill_rect(col, top, SWATCH, SWATCH, color);
                (name(c), col + SWATCH + 4)
            }
        };
        let at = Point::new(label_col as i32, top as i32);
        // Drawing on an RgbImage cannot fail (Infallible).
        let _ = Text::with_baseline(&label, at, text, Baseline::Top).draw(&mut img);
    }
    Ok(img)
}

/// Writes [`bev_image_with_legend`] as a PNG.
pub fn write_bev_png(
    path: &Path,
    occupancy: ArrayView3<'_, u8>,
    labels: ArrayView3<'_, u8>,
    colors: &[[u8; 3]],
    legend: &Legend<'_>,
) -> Result<()> {
    bev_image_with_legend(occupancy, labels, colors, legend)?.write_png(path)
}

/// Where voxel (0, 0, 0) sits and how big a voxel is at the labels' scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VoxelGeometry {
    /// World position of the grid's minimum corner, metres.
    pub origin: [f32; 3],
    /// Edge length of one voxel of the label grid being written, metres.
    pub voxel_size: f32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PlyFormat {
    #[default]
    Binary,
    Ascii,
}

/// Writes the centre of every non-empty voxel (class not 0 and not ignore) with its class colour and id.
/// Returns the number of points written.
pub fn write_ply(
    path: &Path,
    labels: ArrayView3<'_, u8>,
    geometry: VoxelGeometry,
    colors: &[[u8; 3]],
    format: PlyFormat,
) -> Result<usize> {
    let points: Vec<([f32; 3], u8)> = labels
        .indexed_iter()
        .filter(|&(_, &c)| c != 0 && c != IGNORE_LABEL)
        .map(|((x, y, z), &c)| {
            let centre = |i: usize, o: f32| o + (i as f32 + 0.5) * geometry.voxel_size;
            (
                [
                    centre(x, geometry.origin[0]),
                    centre(y, geometry.origin[1]),
                    centre(z, geometry.origin[2]),
                ],
                c,
            )
        })
        .collect();
    let color = |c: u8| colors.get(c as usize).copied().unwrap_or([255, 255, 255]);
    write_atomic_with(path, |w| {
        let fmt = match format {
            PlyFormat::Binary => "binary_little_endian",
            PlyFormat::Ascii => "ascii",
        };
        write!(
            w,
            "ply\nformat {fmt} 1.0\ncomment lmsc-runtime voxel centres, metres, sensor frame\n\
             element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar label\n\
             end_header\n",
            points.len()
        )?;
        for &(p, c) in &points {
            let [r, g, b] = color(c);
            match format {
                PlyFormat::Ascii => writeln!(w, "{} {} {} {r} {g} {b} {c}", p[0], p[1], p[2])?,
                PlyFormat::Binary => {
                    for v in p {
                        w.write_all(&v.to_le_bytes())?;
                    }
                    w.write_all(&[r, g, b, c])?;
                }
            }
        }
        Ok(())
    })?;
    Ok(points.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;

    fn colors() -> Vec<[u8; 3]> {
        (0..20u8).map(|c| [c * 10, 255 - c * 10, c]).collect()
    }

    #[test]
    fn bev_puts_forward_up_and_left_left_and_uses_the_top_class() {
        let mut occ = Array3::<u8>::zeros((16, 16, 8));
        occ[[15, 15, 0]] = 1; // far-left corner, low
        occ[[0, 0, 7]] = 1; // near-right corner, high
        let mut lab = Array3::<u8>::zeros((4, 4, 2));
        lab[[3, 3, 0]] = 5;
        lab[[3, 3, 1]] = 9; // top-most wins
        lab[[0, 0, 0]] = IGNORE_LABEL; // ignore is not drawn
        let img = bev_image(occ.view(), lab.view(), &colors()).unwrap();
        let k = PANEL_PIXELS / 16;
        assert_eq!((img.width, img.height), (2 * 16 * k + GAP, 16 * k));
        // Input: top-left pixel is x=15 (far), y=15 (left); low voxel is dimmer than the high one.
        let far_left = img.pixel(0, 0).unwrap();
        let near_right = img.pixel(16 * k - 1, 16 * k - 1).unwrap();
        assert!(far_left[0] > BACKGROUND[0] && near_right[0] > far_left[0]);
        assert_eq!(img.pixel(k * 8, k * 8), Some(BACKGROUND));
        // Prediction panel: class 9 at its top-left, background where only ignore was.
        let left = 16 * k + GAP;
        assert_eq!(img.pixel(left, 0), Some(colors()[9]));
        assert_eq!(img.pixel(img.width - 1, img.height - 1), Some(BACKGROUND));
        assert_eq!(img.pixel(16 * k, 0), Some(GAP_COLOR));
        assert_eq!(img.pixel(img.width, 0), None);
    }

    /// The legend sits below the two panels, which it leaves as they were, and shows a swatch for each
    /// class present (only those) and the scale bar.
    #[test]
    fn legend_names_only_the_classes_present() {
        let occ = Array3::<u8>::ones((16, 16, 8));
        let mut lab = Array3::<u8>::zeros((16, 16, 8));
        lab[[0, 0, 0]] = 9;
        lab[[5, 5, 5]] = 4;
        lab[[6, 6, 6]] = IGNORE_LABEL;
        let names: Vec<String> = (0..20).map(|c| format!("c{c}")).collect();
        let legend = Legend {
            class_names: &names,
            voxel_size: 0.2,
        };
        let bev = bev_image(occ.view(), lab.view(), &colors()).unwrap();
        let img = bev_image_with_legend(occ.view(), lab.view(), &colors(), &legend).unwrap();
        assert_eq!(img.width, bev.width);
        assert!(img.height > bev.height);
        assert_eq!(&img.data[..bev.data.len()], &bev.data[..]);
        let strip: Vec<[u8; 3]> = (bev.height..img.height)
            .flat_map(|r| (0..img.width).map(move |c| (c, r)))
            .filter_map(|(c, r)| img.pixel(c, r))
            .collect();
        let shows = |c: usize| strip.contains(&colors()[c]);
        assert!(shows(9) && shows(4), "a present class has no swatch");
        assert!(!shows(7) && !shows(1), "an absent class has a swatch");
        assert!(strip.contains(&TEXT), "no scale bar or names");
    }

    #[test]
    fn bev_rejects_mismatched_areas() {
        let occ = Array3::<u8>::zeros((16, 16, 8));
        let lab = Array3::<u8>::zeros((3, 4, 2));
        assert!(bev_image(occ.view(), lab.view(), &colors()).is_err());
    }

    #[test]
    fn png_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let occ = Array3::<u8>::ones((8, 8, 4));
        let lab = Array3::<u8>::from_elem((8, 8, 4), 3);
        let img = bev_image(occ.view(), lab.view(), &colors()).unwrap();
        img.write_png(&p).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(
            (info.width as usize, info.height as usize),
            (img.width, img.height)
        );
        assert_eq!(&buf[..info.buffer_size()], &img.data[..]);
    }

    #[test]
    fn ply_has_one_vertex_per_non_empty_voxel_at_its_centre() {
        let dir = tempfile::tempdir().unwrap();
        let mut lab = Array3::<u8>::zeros((4, 4, 2));
        lab[[1, 2, 1]] = 7;
        lab[[3, 0, 0]] = 1;
        lab[[2, 2, 0]] = IGNORE_LABEL;
        let geo = VoxelGeometry {
            origin: [0.0, -25.6, -2.0],
            voxel_size: 0.8,
        };
        let a = dir.path().join("a.ply");
        assert_eq!(
            write_ply(&a, lab.view(), geo, &colors(), PlyFormat::Ascii).unwrap(),
            2
        );
        let text = std::fs::read_to_string(&a).unwrap();
        let body: Vec<&str> = text.split("end_header\n").nth(1).unwrap().lines().collect();
        assert!(text.contains("element vertex 2\n"));
        let v: Vec<f32> = body[0]
            .split(' ')
            .take(3)
            .map(|s| s.parse().unwrap())
            .collect();
        assert!(
            (v[0] - 1.2).abs() < 1e-5 && (v[1] + 23.6).abs() < 1e-5 && (v[2] + 0.8).abs() < 1e-5
        );
        assert!(body[0].ends_with(" 7"));
        let b = dir.path().join("b.ply");
        write_ply(&b, lab.view(), geo, &colors(), PlyFormat::Binary).unwrap();
        let bytes = std::fs::read(&b).unwrap();
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        assert_eq!(bytes.len() - header_end, 2 * (12 + 4));
    }
}
