//! Exact ray intersection with the world's analytic primitives (yawed boxes, vertical cylinders,
//! ellipsoids). Everything is f64: world coordinates reach hundreds of metres and hits must stay
//! centimetre-exact.

pub type V3 = [f64; 3];

#[inline]
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A solid in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Box with half extents `h`, rotated by `yaw` about the vertical axis through `c`.
    Box { c: V3, h: V3, cos: f64, sin: f64 },
    /// Upright cylinder.
    Cylinder {
        c: [f64; 2],
        r: f64,
        z0: f64,
        z1: f64,
    },
    /// Axis-aligned ellipsoid (tree crowns, heads, bushes).
    Ellipsoid { c: V3, r: V3 },
}

/// Where a ray is inside a shape: entry and exit distances and the outward normal at entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Span {
    pub t_in: f64,
    pub t_out: f64,
    pub normal: V3,
}

impl Shape {
    pub fn yawed_box(c: V3, h: V3, yaw: f64) -> Shape {
        Shape::Box {
            c,
            h,
            cos: yaw.cos(),
            sin: yaw.sin(),
        }
    }

    /// Footprint bounds `(x0, y0, x1, y1)`, for the spatial grid.
    pub fn xy_bounds(&self) -> [f64; 4] {
        match *self {
            Shape::Box { c, h, cos, sin } => {
                let ex = h[0] * cos.abs() + h[1] * sin.abs();
                let ey = h[0] * sin.abs() + h[1] * cos.abs();
                [c[0] - ex, c[1] - ey, c[0] + ex, c[1] + ey]
            }
            Shape::Cylinder { c, r, .. } => [c[0] - r, c[1] - r, c[0] + r, c[1] + r],
            Shape::Ellipsoid { c, r } => [c[0] - r[0], c[1] - r[1], c[0] + r[0], c[1] + r[1]],
        }
    }

    /// Moves the shape by `(dx, dy)` after rotating it by `yaw` about the origin (for object templates).
    pub fn placed(&self, x: f64, y: f64, yaw: f64) -> Shape {
        let (s, c) = yaw.sin_cos();
        let rot = |p: [f64; 2]| [x + c * p[0] - s * p[1], y + s * p[0] + c * p[1]];
        match *self {
            Shape::Box { c: bc, h, cos, sin } => {
                let p = rot([bc[0], bc[1]]);
                // Compose the yaws: (cos, sin) of (template yaw + placement yaw).
                Shape::Box {
                    c: [p[0], p[1], bc[2]],
                    h,
                    cos: cos * c - sin * s,
                    sin: sin * c + cos * s,
                }
            }
            Shape::Cylinder { c: cc, r, z0, z1 } => Shape::Cylinder {
                c: rot(cc),
                r,
                z0,
                z1,
            },
            Shape::Ellipsoid { c: ec, r } => {
                let p = rot([ec[0], ec[1]]);
                Shape::Ellipsoid {
                    c: [p[0], p[1], ec[2]],
                    r,
                }
            }
        }
    }

    /// The part of the ray `o + t d` (d unit) inside the shape with `t_out > t_min`, if any.
    pub fn intersect(&self, o: V3, d: V3, t_min: f64) -> Option<Span> {
        let span = match *self {
            Shape::Box { c, h, cos, sin } => {
                let rx = o[0] - c[0];
                let ry = o[1] - c[1];
                let lo = [cos * rx + sin * ry, -sin * rx + cos * ry, o[2] - c[2]];
                let ld = [cos * d[0] + sin * d[1], -sin * d[0] + cos * d[1], d[2]];
                let (mut t0, mut t1, mut axis, mut sign) =
                    (f64::NEG_INFINITY, f64::INFINITY, 0, 1.0);
                for a in 0..3 {
                    if ld[a].abs() < 1e-12 {
                        if lo[a].abs() > h[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let (mut ta, mut tb) = ((-h[a] - lo[a]) * inv, (h[a] - lo[a]) * inv);
                    let mut s = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        s = 1.0;
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis = a;
                        sign = s;
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                let mut n = [0.0; 3];
                n[axis] = sign;
                let normal = [cos * n[0] - sin * n[1], sin * n[0] + cos * n[1], n[2]];
                Span {
                    t_in: t0,
                    t_out: t1,
                    normal,
                }
            }
            Shape::Cylinder { c, r, z0, z1 } => {
                let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
                let a = d[0] * d[0] + d[1] * d[1];
                let (mut t0, mut t1, mut normal);
                if a < 1e-12 {
                    if ox * ox + oy * oy > r * r {
                        return None;
                    }
                    t0 = f64::NEG_INFINITY;
                    t1 = f64::INFINITY;
                    normal = [0.0, 0.0, 1.0];
                } else {
                    let b = ox * d[0] + oy * d[1];
                    let cc = ox * ox + oy * oy - r * r;
                    let disc = b * b - a * cc;
                    if disc < 0.0 {
                        return None;
                    }
                    let q = disc.sqrt();
                    t0 = (-b - q) / a;
                    t1 = (-b + q) / a;
                    let px = ox + t0 * d[0];
                    let py = oy + t0 * d[1];
                    normal = [px / r, py / r, 0.0];
                }
                if d[2].abs() < 1e-12 {
                    if o[2] < z0 || o[2] > z1 {
                        return None;
                    }
                } else {
                    let (mut za, mut zb) = ((z0 - o[2]) / d[2], (z1 - o[2]) / d[2]);
                    let mut nz = -1.0;
                    if za > zb {
                        std::mem::swap(&mut za, &mut zb);
                        nz = 1.0;
                    }
                    if za > t0 {
                        t0 = za;
                        normal = [0.0, 0.0, nz];
                    }
                    t1 = t1.min(zb);
                }
                if t0 > t1 {
                    return None;
                }
                Span {
                    t_in: t0,
                    t_out: t1,
                    normal,
                }
            }
            Shape::Ellipsoid { c, r } => {
                let lo = [
                    (o[0] - c[0]) / r[0],
                    (o[1] - c[1]) / r[1],
                    (o[2] - c[2]) / r[2],
                ];
                let ld = [d[0] / r[0], d[1] / r[1], d[2] / r[2]];
                let a = dot(ld, ld);
                let b = dot(lo, ld);
                let cc = dot(lo, lo) - 1.0;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let q = disc.sqrt();
                let t0 = (-b - q) / a;
                let t1 = (-b + q) / a;
                let p = add(lo, scale(ld, t0));
                let n = [p[0] / r[0], p[1] / r[1], p[2] / r[2]];
                let len = dot(n, n).sqrt().max(1e-12);
                Span {
                    t_in: t0,
                    t_out: t1,
                    normal: scale(n, 1.0 / len),
                }
            }
        };
        if span.t_out <= t_min {
            None
        } else {
            Some(span)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_are_exact() {
        let x = [1.0, 0.0, 0.0];
        let b = Shape::yawed_box([10.0, 0.0, 0.0], [1.0, 2.0, 3.0], 0.0);
        let s = b.intersect([0.0; 3], x, 0.0).unwrap();
        assert!((s.t_in - 9.0).abs() < 1e-12 && (s.t_out - 11.0).abs() < 1e-12);
        assert_eq!(s.normal, [-1.0, 0.0, 0.0]);
        // Rotated 90 degrees the long side faces the ray.
        let b = Shape::yawed_box(
            [10.0, 0.0, 0.0],
            [1.0, 2.0, 3.0],
            std::f64::consts::FRAC_PI_2,
        );
        let s = b.intersect([0.0; 3], x, 0.0).unwrap();
        assert!((s.t_in - 8.0).abs() < 1e-9, "{s:?}");
        assert!(b.intersect([0.0, 5.0, 0.0], x, 0.0).is_none());

        let c = Shape::Cylinder {
            c: [5.0, 0.0],
            r: 0.5,
            z0: -1.0,
            z1: 1.0,
        };
        let s = c.intersect([0.0; 3], x, 0.0).unwrap();
        assert!((s.t_in - 4.5).abs() < 1e-12);
        assert!(c.intersect([0.0, 0.0, 2.0], x, 0.0).is_none());
        let down = [0.0, 0.0, -1.0];
        let s = c.intersect([5.0, 0.0, 3.0], down, 0.0).unwrap();
        assert!((s.t_in - 2.0).abs() < 1e-12 && s.normal == [0.0, 0.0, 1.0]);

        let e = Shape::Ellipsoid {
            c: [0.0, 0.0, 10.0],
            r: [1.0, 1.0, 2.0],
        };
        let s = e.intersect([0.0; 3], [0.0, 0.0, 1.0], 0.0).unwrap();
        assert!((s.t_in - 8.0).abs() < 1e-12 && (s.t_out - 12.0).abs() < 1e-12);
        assert!(e.intersect([0.0; 3], [0.0, 0.0, 1.0], 13.0).is_none());
    }

    #[test]
    fn placement_rotates_templates() {
        let b = Shape::yawed_box([1.0, 0.0, 0.5], [0.5, 0.5, 0.5], 0.0);
        let p = b.placed(10.0, 0.0, std::f64::consts::FRAC_PI_2);
        match p {
            Shape::Box { c, .. } => {
                assert!((c[0] - 10.0).abs() < 1e-12 && (c[1] - 1.0).abs() < 1e-12);
            }
            _ => unreachable!(),
        }
    }
}
