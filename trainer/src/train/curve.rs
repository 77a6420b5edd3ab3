//! The training-curve PNG: loss per epoch (left) and validation IoU / mIoU at 1:1 (right).
//!
//! Drawn with embedded-graphics' primitives and built-in bitmap font (no system fonts needed) on the
//! runtime's [`RgbImage`], which encodes the PNG.

use super::run_log::EpochRecord;
use anyhow::Result;
use embedded_graphics::mono_font::{ascii::FONT_6X10, MonoTextStyle};
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::*;
use embedded_graphics::primitives::{Circle, Line, PrimitiveStyle, Rectangle};
use embedded_graphics::text::Text;
use lmsc_cli::render::RgbImage;
use lmsc_runtime::fsutil::write_atomic;
use lmsc_runtime::grid::Scale;
use std::path::Path;

struct Series<'a> {
    name: &'a str,
    color: Rgb888,
    points: Vec<(f64, f64)>,
}

/// One panel: axes, min/max tick labels and a polyline per series, with a legend.
fn panel(c: &mut RgbImage, area: Rectangle, title: &str, series: &[Series]) {
    let black = Rgb888::new(30, 30, 30);
    let grey = Rgb888::new(200, 200, 200);
    let text = MonoTextStyle::new(&FONT_6X10, black);
    let (x0, y0) = (area.top_left.x + 50, area.top_left.y + 20);
    let (w, h) = (area.size.width as i32 - 70, area.size.height as i32 - 50);
    let pts = series.iter().flat_map(|s| s.points.iter());
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        xmin = xmin.min(x);
        xmax = xmax.max(x);
        ymin = ymin.min(y);
        ymax = ymax.max(y);
    }
    if xmin > xmax {
        (xmin, xmax, ymin, ymax) = (0.0, 1.0, 0.0, 1.0);
    }
    if xmax - xmin < 1e-9 {
        xmax = xmin + 1.0;
    }
    if ymax - ymin < 1e-9 {
        ymax = ymin + 1e-3;
    }
    let px = |x: f64| x0 + ((x - xmin) / (xmax - xmin) * w as f64).round() as i32;
    let py = |y: f64| y0 + h - ((y - ymin) / (ymax - ymin) * h as f64).round() as i32;
    let _ = Text::new(title, Point::new(x0, y0 - 8), text).draw(c);
    let frame = PrimitiveStyle::with_stroke(grey, 1);
    let _ = Rectangle::new(Point::new(x0, y0), Size::new(w as u32, h as u32))
        .into_styled(frame)
        .draw(c);
    let _ = Text::new(
        &format!("{ymax:.3}"),
        Point::new(area.top_left.x + 2, y0 + 4),
        text,
    )
    .draw(c);
    let _ = Text::new(
        &format!("{ymin:.3}"),
        Point::new(area.top_left.x + 2, y0 + h + 3),
        text,
    )
    .draw(c);
    let _ = Text::new(&format!("{xmin:.0}"), Point::new(x0 - 3, y0 + h + 14), text).draw(c);
    let _ = Text::new(
        &format!("{xmax:.0}"),
        Point::new(x0 + w - 10, y0 + h + 14),
        text,
    )
    .draw(c);
    let _ = Text::new("epoch", Point::new(x0 + w / 2 - 15, y0 + h + 14), text).draw(c);
    for (k, s) in series.iter().enumerate() {
        let style = PrimitiveStyle::with_stroke(s.color, 2);
        for pair in s.points.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let _ = Line::new(Point::new(px(a.0), py(a.1)), Point::new(px(b.0), py(b.1)))
                .into_styled(style)
                .draw(c);
        }
        for &(x, y) in &s.points {
            let _ = Circle::with_center(Point::new(px(x), py(y)), 5)
                .into_styled(PrimitiveStyle::with_fill(s.color))
                .draw(c);
        }
        let ly = y0 + 12 + 12 * k as i32;
        let _ = Line::new(Point::new(x0 + 8, ly - 3), Point::new(x0 + 24, ly - 3))
            .into_styled(style)
            .draw(c);
        let _ = Text::new(
            s.name,
            Point::new(x0 + 28, ly),
            MonoTextStyle::new(&FONT_6X10, s.color),
        )
        .draw(c);
    }
}

pub fn render_curve(records: &[EpochRecord]) -> Result<Vec<u8>> {
    let (w, h) = (960u32, 400u32);
    let mut c = RgbImage::new(w as usize, h as usize, [255; 3]);
    let e = |r: &EpochRecord| r.epoch as f64;
    let val1 = |f: fn(&super::run_log::ScaleMetrics) -> f64| -> Vec<(f64, f64)> {
        records
            .iter()
            .filter_map(|r| r.val_at(Scale::S1_1).map(|m| (e(r), f(m))))
            .collect()
    };
    let loss = [
        Series {
            name: "train loss",
            color: Rgb888::new(30, 90, 200),
            points: records.iter().map(|r| (e(r), r.train_loss)).collect(),
        },
        Series {
            name: "val loss 1:1",
            color: Rgb888::new(220, 100, 20),
            points: val1(|m| m.loss),
        },
    ];
    let quality = [
        Series {
            name: "val IoU 1:1 (%)",
            color: Rgb888::new(40, 160, 60),
            points: val1(|m| 100.0 * m.iou),
        },
        Series {
            name: "val mIoU 1:1 (%)",
            color: Rgb888::new(180, 40, 160),
            points: val1(|m| 100.0 * m.miou),
        },
    ];
    panel(
        &mut c,
        Rectangle::new(Point::new(0, 0), Size::new(w / 2, h)),
        "loss",
        &loss,
    );
    panel(
        &mut c,
        Rectangle::new(Point::new(w as i32 / 2, 0), Size::new(w / 2, h)),
        "validation",
        &quality,
    );
    c.encode_png()
}

pub fn write_curve(path: &Path, records: &[EpochRecord]) -> Result<()> {
    Ok(write_atomic(path, &render_curve(records)?)?)
}
