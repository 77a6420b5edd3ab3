//! The as-conv2d lowering of the heads' 3D convolutions, on volumes folded to `[B*L, C, X, Y]`
//! (height slots as batch items): ONNX Runtime runs 2D convolutions with its NCHWc kernels, several
//! times faster per FLOP than the vol2col + SGEMM path a Conv3d takes.
//!
//! A Conv3d computes `out[z] = sum_kz W[kz] (*2D) in[z + kz*d - pad]`. Here a 2D convolution produces a
//! *group* of output heights `base + r` (`r` in `rel`) per batch item. The input heights such a group
//! reads, `base + s` for `s` in S = {r + kz*d - pad}, are gathered (one Gather along z) into
//! `[B*P, |S|*C, X, Y]`, and one Conv2d with weight `[|rel|*Cout, |S|*C, k, k]` (the 3D weight, zero where
//! a tap does not apply) yields `[B*P, |rel|*Cout, X, Y]`, which is `[B*P*|rel|, Cout, X, Y]` in memory.
//! Exactly the Conv3d's math.
//!
//! Groups of two heights `(z, z+d)` read only four input heights, so a head conv with 8 channels becomes
//! a 32 -> 16 channel 2D convolution: channel counts that are multiples of 16 are what the NCHWc kernels
//! need, and 6 of its 8 taps are used. Output slots may therefore hold heights out of order; each folded
//! value carries its [`ZOrder`], and a later Gather reads through it.
//!
//! A convolution's output stays in its grouped shape `[B*P, |rel|*Cout, X, Y]` (no Reshape after it), so
//! ONNX Runtime can fuse the following Relu, and Adds of equally grouped values stay in NCHWc layout.

use super::proto::{attr_int, attr_ints, GraphBuilder};
use anyhow::{ensure, Result};
use std::collections::HashMap;

/// Which height each z slot of a folded value `[B, L, C, X, Y]` holds. `None` marks a slot past the top
/// of the volume (a group that overhangs it); its contents are garbage and never read.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ZOrder(pub Vec<Option<usize>>);

impl ZOrder {
    pub fn natural(z: usize) -> ZOrder {
        ZOrder((0..z).map(Some).collect())
    }

    pub fn is_natural(&self) -> bool {
        self.0.iter().enumerate().all(|(i, s)| *s == Some(i))
    }

    pub fn slots(&self) -> usize {
        self.0.len()
    }

    /// The slot holding each height `0..z`.
    fn slot_of(&self, z: usize) -> Result<Vec<usize>> {
        let mut slot = vec![usize::MAX; z];
        for (i, h) in self.0.iter().enumerate() {
            if let Some(h) = *h {
                ensure!(
                    h < z && slot[h] == usize::MAX,
                    "z order {self:?} is not a permutation of 0..{z}"
                );
                slot[h] = i;
            }
        }
        ensure!(
            slot.iter().all(|&s| s != usize::MAX),
            "z order {self:?} misses a height of 0..{z}"
        );
        Ok(slot)
    }
}

/// The output heights of one 2D convolution's batch items: `base + r` for each base, `r` in `rel`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grouping {
    pub rel: Vec<usize>,
    pub bases: Vec<usize>,
}

impl Grouping {
    /// `g` consecutive heights per group (the last group may overhang the top).
    pub fn consecutive(g: usize, z: usize) -> Grouping {
        Grouping {
            rel: (0..g).collect(),
            bases: (0..z).step_by(g).collect(),
        }
    }

    /// Pairs `(z, z+delta)`, in blocks of `2*delta` heights (the last block may overhang the top).
    pub fn pairs(delta: usize, z: usize) -> Grouping {
        let bases = (0..z)
            .step_by(2 * delta)
            .flat_map(|block| block..block + delta)
            .collect();
        Grouping {
            rel: vec![0, delta],
            bases,
        }
    }

    pub fn output_order(&self, z: usize) -> ZOrder {
        ZOrder(
            self.bases
                .iter()
                .flat_map(|b| self.rel.iter().map(move |r| b + r))
                .map(|h| (h < z).then_some(h))
                .collect(),
        )
    }

    /// The input height offsets S the groups read, keeping only offsets that reach a real height for
    /// some group whose output is real (the others only ever see zero padding).
    pub fn input_offsets(&self, taps: &[i64], z: usize) -> Vec<i64> {
        let mut s: Vec<i64> = Vec::new();
        for &base in &self.bases {
            for &r in &self.rel {
                if base + r >= z {
                    continue;
                }
                for &t in taps {
                    let h = (base + r) as i64 + t;
                    if (0..z as i64).contains(&h) {
                        s.push(r as i64 + t);
                    }
                }
            }
        }
        s.sort_unstable();
        s.dedup();
        s
    }

    /// Rough cost in multiply-accumulates per output pixel: the NCHWc kernels pad output channels to
    /// blocks of 16 and need input channels below 16 or a multiple of 16 (otherwise the convolution
    /// falls back to im2col + SGEMM, about 3x slower per FLOP here); every gathered value costs about
    /// 100 MACs of copying (gather, reorder to NCHWc). The weights of both terms were fitted to
    /// onnxruntime 1.31 timings of 8-channel heads on this project's CPU.
    fn cost(&self, taps: &[i64], cin: usize, cout: usize, k: usize, z: usize) -> f64 {
        let groups = self.bases.len() as f64;
        let cin2 = self.input_offsets(taps, z).len() * cin;
        let cout2 = (self.rel.len() * cout).div_ceil(16) * 16;
        let penalty = if cin2 < 16 || cin2.is_multiple_of(16) {
            1.0
        } else {
            3.0
        };
        groups * (cin2 * cout2 * k * k) as f64 * penalty + 100.0 * groups * cin2 as f64
    }
}

/// The z offset each kernel tap reads, relative to the output height.
pub fn tap_offsets(k: usize, pad: usize, dilation: usize) -> Vec<i64> {
    (0..k)
        .map(|kz| (kz * dilation) as i64 - pad as i64)
        .collect()
}

/// The cheapest grouping by `Grouping::cost`, or `forced` consecutive heights per group.
/// `natural` restricts the choice to groupings whose output is in natural z order.
#[allow(clippy::too_many_arguments)]
pub fn choose_grouping(
    taps: &[i64],
    dilation: usize,
    cin: usize,
    cout: usize,
    k: usize,
    z: usize,
    forced: Option<usize>,
    natural: bool,
) -> Grouping {
    if let Some(g) = forced {
        return Grouping::consecutive(g, z);
    }
    let mut candidates: Vec<Grouping> = [1, 2, 4]
        .iter()
        .map(|&g| Grouping::consecutive(g, z))
        .collect();
    if dilation > 1 && !natural {
        candidates.push(Grouping::pairs(dilation, z));
    }
    let mut best = candidates.remove(0);
    let mut best_cost = best.cost(taps, cin, cout, k, z);
    for c in candidates {
        let cost = c.cost(taps, cin, cout, k, z);
        if cost < best_cost {
            best = c;
            best_cost = cost;
        }
    }
    best
}

/// Shapes of one folded Conv3d: channels, kernel, and the (x, y) sides in and out.
pub struct FoldedConv<'a> {
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub pad: usize,
    pub dilation: usize,
    /// `[cout, cin, k, k, k]` over (z, x, y), BatchNorm already folded.
    pub weight: &'a [f64],
    pub bias: &'a [f64],
    /// Height of the volume, and its (x, y) sides.
    pub z: usize,
    pub xy_in: (usize, usize),
}

/// A folded volume: tensor `name` of shape `[B*L/group, group*C, X, Y]` whose L slots hold the heights
/// in `order`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Folded {
    pub name: String,
    pub order: ZOrder,
    pub group: usize,
}

/// Per-graph memo of the zero-padded `[B, L+1, C, X, Y]` copy of each folded value, so the three head
/// branches that gather from the same input pad it once.
#[derive(Default)]
pub struct PadCache(HashMap<String, String>);

/// Emits the gather and the 2D convolution for one Conv3d on `x`. `natural` asks for an output in
/// natural z order (cheaper where it meets a naturally ordered value in an Add).
pub fn conv3d(
    b: &mut GraphBuilder,
    pads: &mut PadCache,
    hint: &str,
    x: &Folded,
    conv: &FoldedConv,
    forced_group: Option<usize>,
    natural: bool,
) -> Result<Folded> {
    let order = &x.order;
    let FoldedConv {
        cin: c,
        cout,
        k,
        pad,
        dilation,
        z,
        ..
    } = *conv;
    ensure!(
        forced_group.is_none_or(|g| g >= 1),
        "{hint}: z group must be at least 1"
    );
    let taps = tap_offsets(k, pad, dilation);
    let grouping = choose_grouping(&taps, dilation, c, cout, k, z, forced_group, natural);
    let offsets = grouping.input_offsets(&taps, z);
    ensure!(
        !offsets.is_empty(),
        "{hint}: no kernel tap reaches the input"
    );
    let slot = order.slot_of(z)?;
    let zero_slot = order.slots();
    let mut indices = Vec::with_capacity(grouping.bases.len() * offsets.len());
    for &base in &grouping.bases {
        for &s in &offsets {
            let h = base as i64 + s;
            indices.push(if (0..z as i64).contains(&h) {
                slot[h as usize] as i64
            } else {
                zero_slot as i64
            });
        }
    }

    let (xs, ys) = conv.xy_in;
    let dims5 = [-1, zero_slot as i64, c as i64, xs as i64, ys as i64];
    let data = if indices.contains(&(zero_slot as i64)) {
        // One zero slot after the last: where every out-of-range tap reads.
        match pads.0.get(&x.name) {
            Some(p) => p.clone(),
            None => {
                let shape5 = b.i64_tensor(&format!("{hint}.shape5"), &dims5);
                let x5 = b.node("Reshape", hint, &[&x.name, &shape5], vec![]);
                let zpad = b.i64_tensor(&format!("{hint}.zpad"), &[0, 0, 0, 0, 0, 0, 1, 0, 0, 0]);
                let p = b.node("Pad", hint, &[&x5, &zpad], vec![]);
                pads.0.insert(x.name.clone(), p.clone());
                p
            }
        }
    } else {
        let shape5 = b.i64_tensor(&format!("{hint}.shape5"), &dims5);
        b.node("Reshape", hint, &[&x.name, &shape5], vec![])
    };
    let idx = b.i64_tensor_shaped(
        &format!("{hint}.gather"),
        &[grouping.bases.len(), offsets.len()],
        &indices,
    );
    let gathered = b.node("Gather", hint, &[&data, &idx], vec![attr_int("axis", 1)]);
    let cin2 = offsets.len() * c;
    let shape4 = b.i64_tensor(
        &format!("{hint}.shape4"),
        &[-1, cin2 as i64, xs as i64, ys as i64],
    );
    let x4 = b.node("Reshape", hint, &[&gathered, &shape4], vec![]);

    let g = grouping.rel.len();
    let mut w2 = vec![0f32; g * cout * cin2 * k * k];
    for (ri, &r) in grouping.rel.iter().enumerate() {
        for (kz, &t) in taps.iter().enumerate() {
            let Some(si) = offsets.iter().position(|&v| v == r as i64 + t) else {
                continue; // this tap only ever reads zero padding
            };
            for oc in 0..cout {
                for ic in 0..c {
                    for kx in 0..k {
                        for ky in 0..k {
                            let src = (((oc * c + ic) * k + kz) * k + kx) * k + ky;
                            let dst = (((ri * cout + oc) * cin2 + si * c + ic) * k + kx) * k + ky;
                            w2[dst] = conv.weight[src] as f32;
                        }
                    }
                }
            }
        }
    }
    let bias2: Vec<f32> = (0..g)
        .flat_map(|_| conv.bias.iter().map(|&v| v as f32))
        .collect();
    let wt = b.f32_tensor(&format!("{hint}.weight2d"), &[g * cout, cin2, k, k], &w2);
    let bias = b.f32_tensor(&format!("{hint}.bias2d"), &[g * cout], &bias2);
    let y = b.node(
        "Conv",
        hint,
        &[&x4, &wt, &bias],
        vec![
            attr_ints("kernel_shape", &[k as i64; 2]),
            attr_ints("pads", &[pad as i64; 4]),
            attr_ints("dilations", &[dilation as i64; 2]),
        ],
    );
    Ok(Folded {
        name: y,
        order: grouping.output_order(z),
        group: g,
    })
}

/// `x` reshaped (free) to `group` slots per batch item.
pub fn regroup(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Folded,
    group: usize,
    c: usize,
    xy: (usize, usize),
) -> Folded {
    if x.group == group {
        return x.clone();
    }
    let shape = b.i64_tensor(
        &format!("{hint}.regroup"),
        &[-1, (group * c) as i64, xy.0 as i64, xy.1 as i64],
    );
    Folded {
        name: b.node("Reshape", hint, &[&x.name, &shape], vec![]),
        order: x.order.clone(),
        group,
    }
}

/// `x` in natural z order, one slot per batch item: `[B*Z, C, X, Y]`.
pub fn to_natural(
    b: &mut GraphBuilder,
    hint: &str,
    x: &Folded,
    z: usize,
    c: usize,
    xy: (usize, usize),
) -> Result<Folded> {
    let order = &x.order;
    if order.is_natural() {
        return Ok(regroup(b, hint, x, 1, c, xy));
    }
    let slot = order.slot_of(z)?;
    let (xs, ys) = (xy.0 as i64, xy.1 as i64);
    let shape5 = b.i64_tensor(
        &format!("{hint}.shape5"),
        &[-1, order.slots() as i64, c as i64, xs, ys],
    );
    let x5 = b.node("Reshape", hint, &[&x.name, &shape5], vec![]);
    let idx: Vec<i64> = slot.iter().map(|&s| s as i64).collect();
    let idx = b.i64_tensor(&format!("{hint}.order"), &idx);
    let g = b.node("Gather", hint, &[&x5, &idx], vec![attr_int("axis", 1)]);
    let shape4 = b.i64_tensor(&format!("{hint}.shape4"), &[-1, c as i64, xs, ys]);
    Ok(Folded {
        name: b.node("Reshape", hint, &[&g, &shape4], vec![]),
        order: ZOrder::natural(z),
        group: 1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_read_four_heights_and_cover_every_height_once() {
        let taps = tap_offsets(3, 2, 2);
        let g = Grouping::pairs(2, 32);
        assert_eq!(g.input_offsets(&taps, 32), vec![-2, 0, 2, 4]);
        let order = g.output_order(32);
        assert_eq!(order.slots(), 32);
        assert!(order.slot_of(32).is_ok() && !order.is_natural());
        // Height 32 is not a multiple of 2*3: the last block overhangs and its extra slots are padding.
        let g3 = Grouping::pairs(3, 32);
        let o3 = g3.output_order(32);
        assert_eq!(o3.slots(), 36);
        assert_eq!(o3.0.iter().filter(|s| s.is_none()).count(), 4);
        assert!(o3.slot_of(32).is_ok());
    }

    #[test]
    fn taps_that_only_see_padding_are_dropped() {
        // A single slice never sees its dilated neighbours.
        let g = Grouping::consecutive(1, 1);
        assert_eq!(g.input_offsets(&tap_offsets(3, 3, 3), 1), vec![0]);
        assert_eq!(
            Grouping::consecutive(2, 32).input_offsets(&tap_offsets(3, 1, 1), 32),
            vec![-1, 0, 1, 2]
        );
    }

    #[test]
    fn the_cost_model_picks_aligned_groupings_for_the_head() {
        let pick = |d: usize, cin: usize, cout: usize, z: usize| {
            choose_grouping(&tap_offsets(3, d, d), d, cin, cout, 3, z, None, false)
        };
        assert_eq!(pick(1, 8, 8, 32), Grouping::consecutive(2, 32));
        assert_eq!(pick(2, 8, 8, 32), Grouping::pairs(2, 32));
        assert_eq!(pick(3, 8, 8, 32), Grouping::pairs(3, 32));
        assert_eq!(pick(1, 8, 20, 32), Grouping::consecutive(2, 32));
        assert_eq!(pick(1, 1, 8, 32), Grouping::consecutive(2, 32));
    }
}
