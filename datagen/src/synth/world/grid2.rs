//! A uniform 2D grid of indices over the world's footprint: the spatial hash the road's nearest-sample
//! queries and the ray caster's primitive lookups walk.

use super::super::geom::V3;

/// A uniform 2D grid of ids (primitives, centreline samples) over the world's footprint.
pub(super) struct Grid2 {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid2 {
    pub(super) fn covering(
        bounds: impl Iterator<Item = [f64; 4]>,
        cell: f64,
        margin: f64,
    ) -> Grid2 {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for r in bounds {
            b[0] = b[0].min(r[0]);
            b[1] = b[1].min(r[1]);
            b[2] = b[2].max(r[2]);
            b[3] = b[3].max(r[3]);
        }
        if !b[0].is_finite() {
            b = [0.0, 0.0, 1.0, 1.0];
        }
        let (x0, y0) = (b[0] - margin, b[1] - margin);
        let nx = (((b[2] + margin - x0) / cell).ceil() as usize).max(1);
        let ny = (((b[3] + margin - y0) / cell).ceil() as usize).max(1);
        Grid2 {
            x0,
            y0,
            cell,
            nx,
            ny,
            cells: vec![Vec::new(); nx * ny],
        }
    }

    pub(super) fn cell_of(&self, x: f64, y: f64) -> (isize, isize) {
        (
            ((x - self.x0) / self.cell).floor() as isize,
            ((y - self.y0) / self.cell).floor() as isize,
        )
    }

    pub(super) fn insert(&mut self, r: [f64; 4], id: u32) {
        let (i0, j0) = self.cell_of(r[0], r[1]);
        let (i1, j1) = self.cell_of(r[2], r[3]);
        for i in i0.max(0)..=i1.min(self.nx as isize - 1) {
            for j in j0.max(0)..=j1.min(self.ny as isize - 1) {
                self.cells[i as usize * self.ny + j as usize].push(id);
            }
        }
    }

    pub(super) fn for_each_near(&self, p: [f64; 2], r: isize, mut f: impl FnMut(u32)) {
        let (ci, cj) = self.cell_of(p[0], p[1]);
        for i in (ci - r).max(0)..=(ci + r).min(self.nx as isize - 1) {
            for j in (cj - r).max(0)..=(cj + r).min(self.ny as isize - 1) {
                for &id in &self.cells[i as usize * self.ny + j as usize] {
                    f(id);
                }
            }
        }
    }

    /// Visits the cells the 2D ray crosses up to `max_t`, in order; `f(cell, t_exit)` returns false to stop.
    pub(super) fn walk(&self, o: V3, d: V3, max_t: f64, mut f: impl FnMut(&[u32], f64) -> bool) {
        let (mut i, mut j) = self.cell_of(o[0], o[1]);
        let step = |v: f64| if v > 0.0 { 1isize } else { -1 };
        let (si, sj) = (step(d[0]), step(d[1]));
        let next_edge =
            |c: isize, s: isize, o0: f64| o0 + (c + if s > 0 { 1 } else { 0 }) as f64 * self.cell;
        let tx = |c: isize| {
            if d[0].abs() < 1e-12 {
                f64::INFINITY
            } else {
                (next_edge(c, si, self.x0) - o[0]) / d[0]
            }
        };
        let ty = |c: isize| {
            if d[1].abs() < 1e-12 {
                f64::INFINITY
            } else {
                (next_edge(c, sj, self.y0) - o[1]) / d[1]
            }
        };
        let (mut t_x, mut t_y) = (tx(i), ty(j));
        let (dt_x, dt_y) = (
            if d[0].abs() < 1e-12 {
                f64::INFINITY
            } else {
                self.cell / d[0].abs()
            },
            if d[1].abs() < 1e-12 {
                f64::INFINITY
            } else {
                self.cell / d[1].abs()
            },
        );
        let mut t = 0.0;
        while t <= max_t {
            let t_exit = t_x.min(t_y);
            let inside = i >= 0 && j >= 0 && (i as usize) < self.nx && (j as usize) < self.ny;
            if inside && !f(&self.cells[i as usize * self.ny + j as usize], t_exit) {
                return;
            }
            // Once outside and moving away there is nothing left to visit.
            if !inside
                && ((i < 0 && si < 0)
                    || (j < 0 && sj < 0)
                    || (i >= self.nx as isize && si > 0)
                    || (j >= self.ny as isize && sj > 0))
            {
                return;
            }
            t = t_exit;
            if t_x < t_y {
                i += si;
                t_x += dt_x;
            } else {
                j += sj;
                t_y += dt_y;
            }
        }
    }
}
