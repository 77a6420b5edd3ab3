//! The per-row kernel of [`super::Conv2d`]: input tile transforms, the 16 small matrix products per
//! row of tiles in register blocks, and the output transform with bias, ReLU and max-pool.

use super::{lanes, Conv2d, MR, NR};
use crate::native::simd::Simd;
#[cfg(target_arch = "x86_64")]
use crate::native::simd::{Avx2, Avx512};

/// One worker's buffers: the transformed inputs and products of one tile row, and its tile list.
pub(super) struct Scratch {
    pub(super) v: Vec<f32>,
    pub(super) m: Vec<f32>,
    pub(super) list: Vec<u32>,
}

/// One row of tiles and the buffers it works in (sizes checked by [`Conv2d::tile_row`]).
pub(super) struct Row<'a> {
    pub(super) conv: &'a Conv2d,
    pub(super) src: &'a [f32],
    pub(super) i: usize,
    pub(super) ny: usize,
    /// The tiles (columns `j`) to compute, each `< ny / 2`.
    pub(super) list: &'a [u32],
    pub(super) v: &'a mut [f32],
    pub(super) m: &'a mut [f32],
    pub(super) full: Option<&'a mut [f32]>,
    pub(super) pooled: Option<&'a mut [f32]>,
}

impl Row<'_> {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run_avx512(self) {
        // SAFETY: this function enables exactly the features `Avx512` is written for; the caller's
        // contract carries over.
        unsafe { self.run::<Avx512>() }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run_avx2(self) {
        // SAFETY: this function enables exactly the features `Avx2` is written for; the caller's
        // contract carries over.
        unsafe { self.run::<Avx2>() }
    }

    /// # Safety
    /// The CPU runs `S`, and the buffers have the sizes [`Conv2d::tile_row`] checks.
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // the transforms read as their formulas
    pub(super) unsafe fn run<S: Simd>(self) {
        let Row {
            conv,
            src,
            i,
            ny,
            list,
            v,
            m,
            full,
            pooled,
        } = self;
        let (cinp, coutp, l) = (conv.cinp, conv.coutp, S::LANES);
        debug_assert_eq!(l, lanes(conv.isa));
        // V and M hold the listed tiles only, `tiles` rows per transformed position.
        let tiles = list.len();
        let rs = (ny + 2) * cinp;
        let src = src.as_ptr();
        let vp = v.as_mut_ptr();
        let mp = m.as_mut_ptr();
        // SAFETY (whole body): every listed j is < ny / 2 (checked by the caller), so the input tile of
        // (i, j) spans padded rows 2i..2i+4 <= nx + 2 and columns 2j..2j+4 <= ny + 2 of `src`; `v` /
        // `m` hold 16 * (ny / 2) >= 16 * tiles rows of cinp / coutp floats; `full` holds two padded rows
        // and `pooled` one, of which interior pixels 1..=ny (1..=ny / 2) are written; every vector
        // access starts at a multiple of `l` below the padded channel count.
        unsafe {
            // 1. B^T d B for every listed tile (j) and input channel vector, into row q.
            for (q, &j) in list.iter().enumerate() {
                let j = j as usize;
                for cv in (0..cinp).step_by(l) {
                    let at = |r: usize, s: usize| {
                        S::load(src.add((2 * i + r) * rs + (2 * j + s) * cinp + cv))
                    };
                    let mut t = [[S::zero(); 4]; 4];
                    for (r, row) in t.iter_mut().enumerate() {
                        let d = [at(r, 0), at(r, 1), at(r, 2), at(r, 3)];
                        *row = [
                            S::sub(d[0], d[2]),
                            S::add(d[1], d[2]),
                            S::sub(d[2], d[1]),
                            S::sub(d[1], d[3]),
                        ];
                    }
                    for s in 0..4 {
                        let w = [
                            S::sub(t[0][s], t[2][s]),
                            S::add(t[1][s], t[2][s]),
                            S::sub(t[2][s], t[1][s]),
                            S::sub(t[1][s], t[3][s]),
                        ];
                        for (r, x) in w.into_iter().enumerate() {
                            S::store(vp.add(((r * 4 + s) * tiles + q) * cinp + cv), x);
                        }
                    }
                }
            }
            // 2. Sixteen products V_k [tiles x cin] x U_k [cin x coutp].
            for k in 0..16 {
                let vk = vp.add(k * tiles * cinp) as *const f32;
                let uk = conv.u.as_ptr().add(k * cinp * coutp);
                let mk = mp.add(k * tiles * coutp);
                let mut t0 = 0;
                while t0 < tiles {
                    let rows = (tiles - t0).min(MR);
                    let mut c0 = 0;
                    while c0 < coutp {
                        let vecs = ((coutp - c0) / l).min(NR);
                        let (a, b, c) = (vk.add(t0 * cinp), uk.add(c0), mk.add(t0 * coutp + c0));
                        let g = Gemm {
                            a,
                            b,
                            c,
                            cin: conv.cin,
                            lda: cinp,
                            ldb: coutp,
                            ldc: coutp,
                        };
                        match (rows, vecs) {
                            (6, 2) => g.block::<S, 6, 2>(),
                            (6, _) => g.block::<S, 6, 1>(),
                            (5, 2) => g.block::<S, 5, 2>(),
                            (5, _) => g.block::<S, 5, 1>(),
                            (4, 2) => g.block::<S, 4, 2>(),
                            (4, _) => g.block::<S, 4, 1>(),
                            (3, 2) => g.block::<S, 3, 2>(),
                            (3, _) => g.block::<S, 3, 1>(),
                            (2, 2) => g.block::<S, 2, 2>(),
                            (2, _) => g.block::<S, 2, 1>(),
                            (_, 2) => g.block::<S, 1, 2>(),
                            (_, _) => g.block::<S, 1, 1>(),
                        }
                        c0 += vecs * l;
                    }
                    t0 += rows;
                }
            }
            // 3. A^T m A + bias [-> ReLU] [-> 2x2 max], written to the outputs.
            let fp = full.map(|f| f.as_mut_ptr());
            let pp = pooled.map(|p| p.as_mut_ptr());
            let frs = (ny + 2) * coutp;
            for (q, &j) in list.iter().enumerate() {
                let j = j as usize;
                for cv in (0..coutp).step_by(l) {
                    let at = |k: usize| S::load(mp.add((k * tiles + q) * coutp + cv) as *const f32);
                    // p = A^T m: two rows of four.
                    let mut p = [[S::zero(); 4]; 2];
                    for s in 0..4 {
                        let (m0, m1, m2, m3) = (at(s), at(4 + s), at(8 + s), at(12 + s));
                        p[0][s] = S::add(S::add(m0, m1), m2);
                        p[1][s] = S::sub(S::sub(m1, m2), m3);
                    }
                    let bias = S::load(conv.bias.as_ptr().add(cv));
                    let mut y = [[S::zero(); 2]; 2];
                    for e in 0..2 {
                        let q = p[e];
                        y[e][0] = S::add(S::add(S::add(q[0], q[1]), q[2]), bias);
                        y[e][1] = S::add(S::sub(S::sub(q[1], q[2]), q[3]), bias);
                        if conv.relu {
                            y[e][0] = S::relu(y[e][0]);
                            y[e][1] = S::relu(y[e][1]);
                        }
                    }
                    if let Some(fp) = fp {
                        for (e, ye) in y.iter().enumerate() {
                            for (f, yf) in ye.iter().enumerate() {
                                S::store(fp.add(e * frs + (2 * j + f + 1) * coutp + cv), *yf);
                            }
                        }
                    }
                    if let Some(pp) = pp {
                        let mx = S::max(S::max(y[0][0], y[0][1]), S::max(y[1][0], y[1][1]));
                        S::store(pp.add((j + 1) * coutp + cv), mx);
                    }
                }
            }
        }
    }
}

/// One register block of `C = A B`: `ROWS` rows of `A` (`cin` floats each, `lda` apart) times the
/// `VECS` vectors of columns of `B` at `b` (`ldb` apart per input channel).
struct Gemm {
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    cin: usize,
    lda: usize,
    ldb: usize,
    ldc: usize,
}

impl Gemm {
    /// # Safety
    /// The CPU runs `S`; `a` is valid for `ROWS` rows of `cin`, `b` for `cin` rows of `VECS` vectors,
    /// `c` for `ROWS` rows of `VECS` vectors, at the given strides.
    #[inline(always)]
    unsafe fn block<S: Simd, const ROWS: usize, const VECS: usize>(&self) {
        let l = S::LANES;
        // SAFETY: the bounds are the caller's contract.
        unsafe {
            let mut acc = [[S::zero(); VECS]; ROWS];
            for ci in 0..self.cin {
                let mut w = [S::zero(); VECS];
                for (n, wn) in w.iter_mut().enumerate() {
                    *wn = S::load(self.b.add(ci * self.ldb + n * l));
                }
                for (r, accr) in acc.iter_mut().enumerate() {
                    let x = S::splat(*self.a.add(r * self.lda + ci));
                    for (n, an) in accr.iter_mut().enumerate() {
                        *an = S::fma(x, w[n], *an);
                    }
                }
            }
            for (r, accr) in acc.iter().enumerate() {
                for (n, an) in accr.iter().enumerate() {
                    S::store(self.c.add(r * self.ldc + n * l), *an);
                }
            }
        }
    }
}
