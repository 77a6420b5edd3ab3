//! Hand-written kernels for the parts of LMSCNet that ONNX Runtime's CPU kernels serve worst, and
//! the plan that splices them around an ORT run of the rest.
//!
//! * [`stem`]: the first 2D convolution reads a binary grid that is ~0.6% occupied, so it is a scatter of
//!   weight columns from the occupied voxels (~100x less work than the dense convolution).
//! * [`encoder`]: the convolution after it, computed only near occupied columns (its output is one
//!   constant vector elsewhere), with the next block's 2x2 max-pool fused in.
//! * [`chain`]: the encoder convolutions after the stem as Winograd F(2x2, 3x3) ([`conv2d`]), the
//!   first only near occupied columns: ORT runs them near the FMA peak already, so only fewer
//!   multiplies beat it; and [`decoder`] the rest up to the head (with [`deconv`]). Both are read
//!   from the graph itself; with them ORT runs nothing.
//! * [`head`]: the 3D segmentation head, direct 8-channel convolutions with fused epilogues.
//!
//! [`quantize`] can rewrite the ORT part to int8 from activation ranges the exporter measured.
//!
//! The exporter describes the stem, encoder and head in the graph's `lmsc.native` metadata ([`NativeSpec`]): the tensor names
//! where the ORT part starts and stops, and the (BatchNorm-folded) weights. The graph itself stays plain
//! ONNX that any runtime can execute end to end; this is the same math, bit-for-bit modulo float
//! summation order, and the golden tests check it against libtorch and against the pure-ORT path.

pub(crate) mod alloc;
pub mod chain;
pub mod conv2d;
pub mod decoder;
pub mod deconv;
pub mod encoder;
pub mod fusion;
pub mod head;
#[cfg(test)]
mod hostile_dims;
pub(crate) mod par;
pub mod plan;
pub mod plane;
pub mod quantize;
pub mod runner;
pub mod simd;
pub mod spec;
pub mod split;
pub mod stem;
pub mod verify;

pub use plan::{HeadInput, NativePlan, PlanChoice, TrunkInput};
pub use spec::{
    Blob, ConvWeights, FusedHeadSpec, HeadSpec, NativeSpec, NextSpec, Range, StemSpec,
    METADATA_KEY, SPEC_VERSION,
};

/// Dense references the kernels' tests compare against.
#[cfg(test)]
pub(crate) mod reference {
    use super::ConvWeights;

    /// `relu(conv2d(input))`, 3x3, zero padding 1, on a channel-major `[cin][nx][ny]` map, in f64.
    pub fn conv2d_relu(input: &[f32], w: &ConvWeights, [cin, nx, ny]: [usize; 3]) -> Vec<f32> {
        let cout = w.shape[0];
        let mut out = vec![0.0; cout * nx * ny];
        for o in 0..cout {
            for x in 0..nx {
                for y in 0..ny {
                    let mut s = w.bias[o] as f64;
                    for i in 0..cin {
                        for kx in 0..3 {
                            for ky in 0..3 {
                                let (ix, iy) = (x + kx, y + ky);
                                if ix < 1 || iy < 1 || ix > nx || iy > ny {
                                    continue;
                                }
                                let v = input[(i * nx + ix - 1) * ny + iy - 1] as f64;
                                s += v * w.weight[((o * cin + i) * 3 + kx) * 3 + ky] as f64;
                            }
                        }
                    }
                    out[(o * nx + x) * ny + y] = s.max(0.0) as f32;
                }
            }
        }
        out
    }
}
