//! LMSCNet (Roldão et al., 3DV 2020) as a [`Graph`], layer by layer as lmscnet.md section 2, with the
//! reference state-dict names so published checkpoints map one to one.

use super::graph::{Graph, Op, ValueId};
use anyhow::{ensure, Result};
use lmsc_runtime::grid::{GridDims, Scale, NUM_CLASSES};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Variant {
    /// Four output heads (1:1, 1:2, 1:4, 1:8), trained with the mean of their losses.
    #[serde(rename = "LMSCNet")]
    Multiscale,
    /// Only the 1:1 head (`LMSCNet_SS`).
    #[serde(rename = "LMSCNet-SS")]
    SingleScale,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Multiscale => "LMSCNet",
            Variant::SingleScale => "LMSCNet-SS",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Input grid (x, y, z); z is the 2D UNet's channel count `f` and every axis must divide by 8.
    pub grid: GridDims,
    pub num_classes: usize,
    pub variant: Variant,
}

impl ModelConfig {
    pub fn semantic_kitti(variant: Variant) -> Self {
        ModelConfig {
            grid: GridDims::SEMANTIC_KITTI,
            num_classes: NUM_CLASSES,
            variant,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.grid.validate()?;
        ensure!(
            self.num_classes >= 2,
            "need at least 2 classes, got {}",
            self.num_classes
        );
        Ok(())
    }
}

fn conv2d(g: &mut Graph, name: &str, x: ValueId, cin: usize, cout: usize, relu: bool) -> ValueId {
    let y = g.add(
        name,
        Op::Conv2d {
            cin,
            cout,
            k: 3,
            pad: 1,
        },
        &[x],
    );
    if relu {
        g.add(format!("{name}.relu"), Op::Relu, &[y])
    } else {
        y
    }
}

/// `Encoder_blockN`: [MaxPool2d(2)] Conv-ReLU-Conv-ReLU; indices follow the reference nn.Sequential.
fn encoder_block(g: &mut Graph, block: usize, x: ValueId, cin: usize, cout: usize) -> ValueId {
    let name = format!("Encoder_block{block}");
    let (x, first) = if block == 1 {
        (x, 0)
    } else {
        (g.add(format!("{name}.0"), Op::MaxPool2d { k: 2 }, &[x]), 1)
    };
    let x = conv2d(g, &format!("{name}.{first}"), x, cin, cout, true);
    conv2d(g, &format!("{name}.{}", first + 2), x, cout, cout, true)
}

fn deconv(
    g: &mut Graph,
    name: &str,
    x: ValueId,
    c: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> ValueId {
    g.add(
        name,
        Op::ConvTranspose2d {
            cin: c,
            cout: c,
            k,
            stride,
            pad,
        },
        &[x],
    )
}

/// `SegmentationHead(1, 8, classes, [1, 2, 3])`: a 2D map `[B, C, X, Y]` read as a one-channel volume
/// of height C, then Conv3d 1->8, a residual sum of three dilated Conv-BN-ReLU-Conv-BN branches, Conv3d 8->K.
fn seg_head(g: &mut Graph, name: &str, x: ValueId, classes: usize) -> ValueId {
    const PLANES: usize = 8;
    let v = g.add(format!("{name}.to_volume"), Op::ChannelsToHeight, &[x]);
    let c0 = Op::Conv3d {
        cin: 1,
        cout: PLANES,
        k: 3,
        pad: 1,
        dilation: 1,
        bias: true,
    };
    let x0 = g.add(format!("{name}.conv0"), c0, &[v]);
    let x0 = g.add(format!("{name}.relu0"), Op::Relu, &[x0]);
    let mut sum: Option<ValueId> = None;
    for (i, d) in [1usize, 2, 3].into_iter().enumerate() {
        let conv = Op::Conv3d {
            cin: PLANES,
            cout: PLANES,
            k: 3,
            pad: d,
            dilation: d,
            bias: false,
        };
        let y = g.add(format!("{name}.conv1.{i}"), conv.clone(), &[x0]);
        let y = g.add(
            format!("{name}.bn1.{i}"),
            Op::BatchNorm3d { c: PLANES },
            &[y],
        );
        let y = g.add(format!("{name}.relu1.{i}"), Op::Relu, &[y]);
        let y = g.add(format!("{name}.conv2.{i}"), conv, &[y]);
        let y = g.add(
            format!("{name}.bn2.{i}"),
            Op::BatchNorm3d { c: PLANES },
            &[y],
        );
        sum = Some(match sum {
            None => y,
            Some(s) => g.add(format!("{name}.sum.{i}"), Op::Add, &[s, y]),
        });
    }
    let Some(sum) = sum else {
        unreachable!("three branches")
    };
    let r = g.add(format!("{name}.residual"), Op::Add, &[sum, x0]);
    let r = g.add(format!("{name}.relu"), Op::Relu, &[r]);
    let cls = Op::Conv3d {
        cin: PLANES,
        cout: classes,
        k: 3,
        pad: 1,
        dilation: 1,
        bias: true,
    };
    let logits = g.add(format!("{name}.conv_classes"), cls, &[r]);
    g.add(
        format!("{name}.to_file_layout"),
        Op::VolumeToFileLayout,
        &[logits],
    )
}

/// Builds the network graph. Node order is the reference forward's execution order.
pub fn build(cfg: &ModelConfig) -> Result<Graph> {
    cfg.validate()?;
    let f = cfg.grid.z;
    let (c1, c2, c3, c4) = (f, f * 3 / 2, 2 * f, f * 5 / 2);
    let (o8, o4, o2) = (f / 8, f / 4, f / 2);
    ensure!(o8 >= 1, "grid height {f} too small: need at least 8 slices");
    let k = cfg.num_classes;
    let mut g = Graph::default();

    let input = g.add("input", Op::Input, &[]);
    let bev = g.add("bev", Op::HeightToChannels, &[input]);
    let skip1 = encoder_block(&mut g, 1, bev, f, c1);
    let skip2 = encoder_block(&mut g, 2, skip1, c1, c2);
    let skip4 = encoder_block(&mut g, 3, skip2, c2, c3);
    let skip8 = encoder_block(&mut g, 4, skip4, c3, c4);

    let out8 = conv2d(&mut g, "conv_out_scale_1_8", skip8, c4, o8, false);
    let up8 = deconv(&mut g, "deconv1_8", out8, o8, 6, 2, 2);
    let cat4 = g.add("cat_1_4", Op::Concat, &[up8, skip4]);
    let d4 = conv2d(&mut g, "conv1_4", cat4, o8 + c3, c3, true);
    let out4 = conv2d(&mut g, "conv_out_scale_1_4", d4, c3, o4, false);

    let up4 = deconv(&mut g, "deconv1_4", out4, o4, 6, 2, 2);
    let x82 = deconv(&mut g, "deconv_1_8__1_2", out8, o8, 4, 4, 0);
    let cat2 = g.add("cat_1_2", Op::Concat, &[up4, skip2, x82]);
    let d2 = conv2d(&mut g, "conv1_2", cat2, o4 + c2 + o8, c2, true);
    let out2 = conv2d(&mut g, "conv_out_scale_1_2", d2, c2, o2, false);

    let up2 = deconv(&mut g, "deconv1_2", out2, o2, 6, 2, 2);
    let x41 = deconv(&mut g, "deconv_1_4__1_1", out4, o4, 4, 4, 0);
    let x81 = deconv(&mut g, "deconv_1_8__1_1", out8, o8, 8, 8, 0);
    let cat1 = g.add("cat_1_1", Op::Concat, &[up2, skip1, x41, x81]);
    let out1 = conv2d(&mut g, "conv1_1", cat1, o2 + c1 + o4 + o8, c1, true);

    // Heads in the reference's state-dict order (1_8, 1_4, 1_2 registered before 1_1 is irrelevant
    // for names); SS keeps only the 1:1 head.
    if cfg.variant == Variant::Multiscale {
        let h8 = seg_head(&mut g, "seg_head_1_8", out8, k);
        let h4 = seg_head(&mut g, "seg_head_1_4", out4, k);
        let h2 = seg_head(&mut g, "seg_head_1_2", out2, k);
        g.outputs
            .extend([(Scale::S1_8, h8), (Scale::S1_4, h4), (Scale::S1_2, h2)]);
    }
    let h1 = seg_head(&mut g, "seg_head_1_1", out1, k);
    g.outputs.insert(0, (Scale::S1_1, h1));
    // Catch a bad grid here rather than at the first forward.
    g.shapes([1, cfg.grid.x, cfg.grid.y, cfg.grid.z])?;
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trainable(g: &Graph, scales: &[Scale]) -> usize {
        g.params(scales)
            .unwrap()
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.numel())
            .sum()
    }

    #[test]
    fn parameter_counts_match_the_paper() {
        let g = build(&ModelConfig::semantic_kitti(Variant::Multiscale)).unwrap();
        assert_eq!(trainable(&g, &[Scale::S1_8]), 239_544);
        assert_eq!(trainable(&g, &[Scale::S1_4]), 283_972);
        assert_eq!(trainable(&g, &[Scale::S1_2]), 319_440);
        assert_eq!(trainable(&g, &[Scale::S1_1]), 348_044);
        let all: usize = g
            .all_params()
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.numel())
            .sum();
        assert_eq!(all, 393_128);
        let ss = build(&ModelConfig::semantic_kitti(Variant::SingleScale)).unwrap();
        let ss_all: usize = ss
            .all_params()
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.numel())
            .sum();
        assert_eq!(ss_all, 348_044);
    }

    #[test]
    fn flops_within_three_percent_of_the_paper() {
        let g = build(&ModelConfig::semantic_kitti(Variant::Multiscale)).unwrap();
        for (scale, paper) in [
            (Scale::S1_8, 4.4),
            (Scale::S1_4, 5.7),
            (Scale::S1_2, 13.7),
            (Scale::S1_1, 72.6),
        ] {
            let gflops = 2.0 * g.macs(scale, [256, 256, 32]).unwrap() as f64 / 1e9;
            assert!(
                (gflops - paper).abs() / paper <= 0.03,
                "{scale}: {gflops:.2} vs paper {paper}"
            );
        }
    }

    #[test]
    fn macs_by_layer_split_the_total() {
        let g = build(&ModelConfig::semantic_kitti(Variant::Multiscale)).unwrap();
        for scale in Scale::ALL {
            let layers = g.macs_by_layer(scale, [256, 256, 32]).unwrap();
            let sum: u64 = layers.iter().map(|(_, m)| m).sum();
            assert_eq!(sum, g.macs(scale, [256, 256, 32]).unwrap(), "{scale}");
        }
        // Encoder_block2: 128^2 pixels x 9 taps x (32x48 + 48x48) (lmscnet.md's layer table).
        let l = g.macs_by_layer(Scale::S1_8, [256, 256, 32]).unwrap();
        let e2 = l.iter().find(|(n, _)| n == "Encoder_block2").unwrap().1;
        assert_eq!(e2, 128 * 128 * 9 * (32 * 48 + 48 * 48));
        assert!(!l.iter().any(|(n, _)| n.starts_with("seg_head_1_1")));
    }

    #[test]
    fn output_shapes_follow_the_scale() {
        let cfg = ModelConfig {
            grid: GridDims::new(32, 16, 8),
            num_classes: 5,
            variant: Variant::Multiscale,
        };
        let g = build(&cfg).unwrap();
        let shapes = g.shapes([2, 32, 16, 8]).unwrap();
        for (scale, v) in &g.outputs {
            let f = scale.factor();
            assert_eq!(shapes[*v], vec![2, 5, 32 / f, 16 / f, 8 / f], "{scale}");
        }
    }

    #[test]
    fn bad_grids_are_rejected() {
        let cfg = ModelConfig {
            grid: GridDims::new(30, 16, 8),
            num_classes: 20,
            variant: Variant::Multiscale,
        };
        assert!(build(&cfg).is_err());
    }
}
