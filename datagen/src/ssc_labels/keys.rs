//! Vote keys: every point of a scan moved into the anchor frame and looked up in the grid, packed as
//! `(voxel << 16) | label` for [`super::votes::Votes`]. The hottest loop of the builder, so one form per
//! instruction set (AVX-512, AVX2, SSE, portable), all giving the same keys.

use super::pose::{self, M4};
use super::GridFrame;
use lmsc_runtime::grid::{GRID_ORIGIN, VOXEL_SIZE};

/// The votes `(voxel << 16) | label` of the points `xyz` moved by `m` that land in the grid, in point
/// order: [`pose::apply`] then [`GridFrame::voxel_of_unchecked`], with the same f32 operations in the
/// same order, on one SSE register per point (lanes x, y, z), and no branch on whether a point is
/// inside, which is unpredictable. ~10^7 points per frame go through here.
#[cfg(target_arch = "x86_64")]
pub(super) fn scan_keys(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx2")
    {
        // SAFETY: the feature was detected at run time.
        unsafe { scan_keys_avx512(f, m, xyz, labels, keys) }
    } else if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was detected at run time.
        unsafe { scan_keys_avx2(f, m, xyz, labels, keys) }
    } else {
        scan_keys_sse(f, m, xyz, labels, keys)
    }
}

/// [`scan_keys`] eight points at a time, for CPUs with AVX2 but not AVX-512 (AMD Zen 2/3, older
/// Intel): the same f32 operations per point (no FMA). Three loads hold eight interleaved points; each
/// axis takes its lanes from all three with two blends and puts them in order with one permute. The
/// kept keys are packed four at a time through a permute table. The tail goes through the SSE form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) fn scan_keys_avx2(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    use std::arch::x86_64::*;
    const L: usize = 8;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y as i32, f.dims.z as i32);
    let bulk = xyz.len() / L * L;
    // Element 3l + a of the 24 floats lies in register (3l + a) / 8, lane (3l + a) % 8; the lanes of
    // one axis cover 0..8 once across the three registers, so two blends gather them and a permute
    // orders them.
    let order = |a: usize| -> [i32; 8] { std::array::from_fn(|l| ((3 * l + a) % 8) as i32) };
    let blend_from = |a: usize, reg: usize| -> [i32; 8] {
        let mut sel = [0i32; 8];
        for l in 0..L {
            if (3 * l + a) / 8 == reg {
                sel[(3 * l + a) % 8] = -1;
            }
        }
        sel
    };
    // For every 4-bit keep mask, the 32-bit lanes that move the kept u64 keys to the front.
    let mut pack = [[0i32; 8]; 16];
    for (mask, p) in pack.iter_mut().enumerate() {
        let kept: Vec<i32> = (0..4).filter(|b| mask >> b & 1 == 1).collect();
        for (n, &b) in kept.iter().enumerate() {
            (p[2 * n], p[2 * n + 1]) = (2 * b, 2 * b + 1);
        }
    }
    let shift = [0.0, f.origin[1] - GRID_ORIGIN[1], 0.0];
    let hi = [f.dims.x as f32, ny as f32, nz as f32];
    let mut kept = 0usize;
    let flat = xyz.as_flattened();
    // SAFETY: the tables are local arrays of 8 i32. In the loop p0 + 8 <= xyz.len(), so the 24 floats
    // and 8 labels read lie inside the slices, and `kept <= p0` keeps the two 4-key stores inside
    // `keys` (the second starts at most 4 keys after `kept`).
    unsafe {
        let load = |t: &[i32; 8]| _mm256_loadu_si256(t.as_ptr().cast());
        let orders = [load(&order(0)), load(&order(1)), load(&order(2))];
        let sel = |a: usize| {
            [
                _mm256_castsi256_ps(load(&blend_from(a, 1))),
                _mm256_castsi256_ps(load(&blend_from(a, 2))),
            ]
        };
        let sels = [sel(0), sel(1), sel(2)];
        let h = _mm256_set1_ps(VOXEL_SIZE);
        let zero = _mm256_setzero_ps();
        for p0 in (0..bulk).step_by(L) {
            let src = flat.as_ptr().add(3 * p0);
            let r = [
                _mm256_loadu_ps(src),
                _mm256_loadu_ps(src.add(8)),
                _mm256_loadu_ps(src.add(16)),
            ];
            let c: [__m256; 3] = std::array::from_fn(|a| {
                let mixed =
                    _mm256_blendv_ps(_mm256_blendv_ps(r[0], r[1], sels[a][0]), r[2], sels[a][1]);
                _mm256_permutevar8x32_ps(mixed, orders[a])
            });
            let mut inside = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
            let mut t = [_mm256_setzero_si256(); 3];
            for a in 0..3 {
                let q = _mm256_add_ps(
                    _mm256_add_ps(
                        _mm256_add_ps(
                            _mm256_mul_ps(_mm256_set1_ps(m[a][0]), c[0]),
                            _mm256_mul_ps(_mm256_set1_ps(m[a][1]), c[1]),
                        ),
                        _mm256_mul_ps(_mm256_set1_ps(m[a][2]), c[2]),
                    ),
                    _mm256_set1_ps(m[a][3]),
                );
                let ta = _mm256_div_ps(
                    _mm256_sub_ps(
                        _mm256_sub_ps(q, _mm256_set1_ps(shift[a])),
                        _mm256_set1_ps(GRID_ORIGIN[a]),
                    ),
                    h,
                );
                inside = _mm256_and_ps(
                    inside,
                    _mm256_and_ps(
                        _mm256_cmp_ps::<_CMP_GE_OQ>(ta, zero),
                        _mm256_cmp_ps::<_CMP_LT_OQ>(ta, _mm256_set1_ps(hi[a])),
                    ),
                );
                t[a] = _mm256_cvttps_epi32(ta);
            }
            // Exact for kept points (every index in range); the others are packed away.
            let v = _mm256_add_epi32(
                _mm256_mullo_epi32(
                    _mm256_add_epi32(_mm256_mullo_epi32(t[0], _mm256_set1_epi32(ny)), t[1]),
                    _mm256_set1_epi32(nz),
                ),
                t[2],
            );
            let lab = _mm_loadu_si128(labels.as_ptr().add(p0).cast());
            let key = |v: __m128i, lab: __m128i| {
                _mm256_or_si256(
                    _mm256_slli_epi64::<16>(_mm256_cvtepu32_epi64(v)),
                    _mm256_cvtepu16_epi64(lab),
                )
            };
            let lo_key = key(_mm256_castsi256_si128(v), lab);
            let hi_key = key(_mm256_extracti128_si256::<1>(v), _mm_srli_si128::<8>(lab));
            let bits = _mm256_movemask_ps(inside) as usize;
            let (lo, hi) = (bits & 15, bits >> 4);
            let out = keys.as_mut_ptr().add(kept);
            _mm256_storeu_si256(
                out.cast(),
                _mm256_permutevar8x32_epi32(lo_key, load(&pack[lo])),
            );
            let out = out.add(lo.count_ones() as usize);
            _mm256_storeu_si256(
                out.cast(),
                _mm256_permutevar8x32_epi32(hi_key, load(&pack[hi])),
            );
            kept += bits.count_ones() as usize;
        }
    }
    let mut tail = Vec::new();
    scan_keys_sse(f, m, &xyz[bulk..], &labels[bulk..], &mut tail);
    keys.truncate(kept);
    keys.extend_from_slice(&tail);
}

/// Lane l of axis a reads element 3l + a of 16 interleaved points (48 floats in three registers): the
/// first permute picks it from the first two registers (index below 32), the second from the third.
#[cfg(target_arch = "x86_64")]
pub(super) fn deinterleave_indices(a: usize) -> ([i32; 16], [i32; 16]) {
    let e = |l: usize| 3 * l + a;
    (
        std::array::from_fn(|l| if e(l) < 32 { e(l) as i32 } else { 0 }),
        std::array::from_fn(|l| {
            if e(l) < 32 {
                l as i32
            } else {
                (e(l) - 16) as i32
            }
        }),
    )
}

/// [`scan_keys`] sixteen points at a time: the same f32 operations per point (no FMA), with the kept
/// keys compressed into place. The tail goes through the SSE form.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
pub(super) fn scan_keys_avx512(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    use std::arch::x86_64::*;
    const L: usize = 16;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y as i32, f.dims.z as i32);
    let bulk = xyz.len() / L * L;
    let mut perm = [[_mm512_setzero_si512(); 2]; 3];
    for (a, p) in perm.iter_mut().enumerate() {
        let (first, second) = deinterleave_indices(a);
        // SAFETY: unaligned loads of two local arrays of 16 i32.
        unsafe {
            p[0] = _mm512_loadu_si512(first.as_ptr().cast());
            p[1] = _mm512_loadu_si512(second.as_ptr().cast());
        }
    }
    let shift = [0.0, f.origin[1] - GRID_ORIGIN[1], 0.0];
    let hi = [f.dims.x as f32, ny as f32, nz as f32];
    let h = _mm512_set1_ps(VOXEL_SIZE);
    let zero = _mm512_setzero_ps();
    let mut kept = 0usize;
    let flat = xyz.as_flattened();
    for p0 in (0..bulk).step_by(L) {
        // SAFETY: p0 + 16 <= xyz.len(), so the 48 floats and 16 labels read lie inside the slices, and
        // `kept <= p0` keeps the compressed stores (at most 16 keys) inside `keys`.
        unsafe {
            let src = flat.as_ptr().add(3 * p0);
            let r = [
                _mm512_loadu_ps(src),
                _mm512_loadu_ps(src.add(16)),
                _mm512_loadu_ps(src.add(32)),
            ];
            let mut c = [zero; 3];
            for a in 0..3 {
                c[a] = _mm512_permutex2var_ps(
                    _mm512_permutex2var_ps(r[0], perm[a][0], r[1]),
                    perm[a][1],
                    r[2],
                );
            }
            let mut inside: __mmask16 = 0xFFFF;
            let mut t = [_mm512_setzero_si512(); 3];
            for a in 0..3 {
                let q = _mm512_add_ps(
                    _mm512_add_ps(
                        _mm512_add_ps(
                            _mm512_mul_ps(_mm512_set1_ps(m[a][0]), c[0]),
                            _mm512_mul_ps(_mm512_set1_ps(m[a][1]), c[1]),
                        ),
                        _mm512_mul_ps(_mm512_set1_ps(m[a][2]), c[2]),
                    ),
                    _mm512_set1_ps(m[a][3]),
                );
                let ta = _mm512_div_ps(
                    _mm512_sub_ps(
                        _mm512_sub_ps(q, _mm512_set1_ps(shift[a])),
                        _mm512_set1_ps(GRID_ORIGIN[a]),
                    ),
                    h,
                );
                inside &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(ta, zero)
                    & _mm512_cmp_ps_mask::<_CMP_LT_OQ>(ta, _mm512_set1_ps(hi[a]));
                t[a] = _mm512_cvttps_epi32(ta);
            }
            // Exact for kept points (every index in range); the others are dropped by the compress.
            let v = _mm512_add_epi32(
                _mm512_mullo_epi32(
                    _mm512_add_epi32(_mm512_mullo_epi32(t[0], _mm512_set1_epi32(ny)), t[1]),
                    _mm512_set1_epi32(nz),
                ),
                t[2],
            );
            let lab = _mm256_loadu_si256(labels.as_ptr().add(p0).cast());
            let lo_key = _mm512_or_si512(
                _mm512_slli_epi64::<16>(_mm512_cvtepu32_epi64(_mm512_castsi512_si256(v))),
                _mm512_cvtepu16_epi64(_mm256_castsi256_si128(lab)),
            );
            let hi_key = _mm512_or_si512(
                _mm512_slli_epi64::<16>(_mm512_cvtepu32_epi64(_mm512_extracti64x4_epi64::<1>(v))),
                _mm512_cvtepu16_epi64(_mm256_extracti128_si256::<1>(lab)),
            );
            let out = keys.as_mut_ptr().add(kept);
            let lo_mask = inside as __mmask8;
            _mm512_mask_compressstoreu_epi64(out.cast(), lo_mask, lo_key);
            _mm512_mask_compressstoreu_epi64(
                out.add(lo_mask.count_ones() as usize).cast(),
                (inside >> 8) as __mmask8,
                hi_key,
            );
            kept += inside.count_ones() as usize;
        }
    }
    let mut tail = Vec::new();
    scan_keys_sse(f, m, &xyz[bulk..], &labels[bulk..], &mut tail);
    keys.truncate(kept);
    keys.extend_from_slice(&tail);
}

#[cfg(target_arch = "x86_64")]
pub(super) fn scan_keys_sse(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    use std::arch::x86_64::*;
    keys.resize(xyz.len(), 0);
    let (ny, nz) = (f.dims.y, f.dims.z);
    let mut kept = 0;
    // SAFETY: SSE2 is part of the x86_64 baseline; no pointer is dereferenced by the intrinsics.
    unsafe {
        let col = |c: usize| _mm_setr_ps(m[0][c], m[1][c], m[2][c], 0.0);
        let (c0, c1, c2, c3) = (col(0), col(1), col(2), col(3));
        // x - 0.0 is x for every x, -0.0 and NaN included, so the unshifted lanes are unchanged.
        let shift = _mm_setr_ps(0.0, f.origin[1] - GRID_ORIGIN[1], 0.0, 0.0);
        let origin = _mm_setr_ps(GRID_ORIGIN[0], GRID_ORIGIN[1], GRID_ORIGIN[2], 0.0);
        let h = _mm_set1_ps(VOXEL_SIZE);
        // Lane 3 computes t = 0, inside 0..1.
        let hi = _mm_setr_ps(f.dims.x as f32, ny as f32, nz as f32, 1.0);
        let zero = _mm_setzero_ps();
        for (p, &l) in xyz.iter().zip(labels) {
            let q = _mm_add_ps(
                _mm_add_ps(
                    _mm_add_ps(
                        _mm_mul_ps(c0, _mm_set1_ps(p[0])),
                        _mm_mul_ps(c1, _mm_set1_ps(p[1])),
                    ),
                    _mm_mul_ps(c2, _mm_set1_ps(p[2])),
                ),
                c3,
            );
            let t = _mm_div_ps(_mm_sub_ps(_mm_sub_ps(q, shift), origin), h);
            let ok = _mm_and_ps(_mm_cmpge_ps(t, zero), _mm_cmplt_ps(t, hi));
            let ti = _mm_cvttps_epi32(t);
            let i = _mm_cvtsi128_si32(ti) as u32 as usize;
            let j = _mm_cvtsi128_si32(_mm_shuffle_epi32::<1>(ti)) as u32 as usize;
            let k = _mm_cvtsi128_si32(_mm_shuffle_epi32::<2>(ti)) as u32 as usize;
            let v = i
                .wrapping_mul(ny)
                .wrapping_add(j)
                .wrapping_mul(nz)
                .wrapping_add(k);
            keys[kept] = ((v as u64) << 16) | l as u64;
            kept += (_mm_movemask_ps(ok) == 0b1111) as usize;
        }
    }
    keys.truncate(kept);
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) use scan_keys_portable as scan_keys;

/// Portable form of the SSE `scan_keys`, same contract and same keys.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
pub(super) fn scan_keys_portable(
    f: &GridFrame,
    m: &M4,
    xyz: &[[f32; 3]],
    labels: &[u16],
    keys: &mut Vec<u64>,
) {
    keys.resize(xyz.len(), 0);
    let mut kept = 0;
    for (p, &l) in xyz.iter().zip(labels) {
        let (v, inside) = f.voxel_of_unchecked(pose::apply(m, *p));
        keys[kept] = ((v as u64) << 16) | l as u64;
        kept += inside as usize;
    }
    keys.truncate(kept);
}
