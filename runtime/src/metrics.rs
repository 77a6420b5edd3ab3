//! Semantic scene completion scores, matching `semantic-kitti-api/evaluate_completion.py` (`lmscnet.md`
//! §5.2): a 20x20 confusion matrix `conf[pred][gt]` over voxels whose truth is not ignore and not invalid,
//! per-class IoU with the reference's +1e-15, mIoU over classes 1..19 (zero-union classes count as 0), and
//! class-agnostic completion precision / recall / IoU.

use crate::error::{bail, invalid, Result};
use crate::grid::{IGNORE_LABEL, NUM_CLASSES};
use crate::labels::CLASS_NAMES;
use serde::ser::{Serialize, SerializeMap, Serializer};
use std::fmt;

/// Epsilon the reference adds to per-class IoU denominators.
const IOU_EPS: f64 = 1e-15;
/// `np.finfo(np.float32).eps`, which the reference adds to precision and recall denominators.
const F32_EPS: f64 = f32::EPSILON as f64;

/// Confusion matrix accumulated over frames; `conf[pred][gt]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Confusion {
    pub conf: [[u64; NUM_CLASSES]; NUM_CLASSES],
}

impl Default for Confusion {
    fn default() -> Self {
        Confusion {
            conf: [[0; NUM_CLASSES]; NUM_CLASSES],
        }
    }
}

impl Confusion {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one frame. `pred` and `gt` are training classes; voxels with `gt == 255` or `invalid != 0` are
    /// skipped. A scored prediction outside 0..19 is an error (the reference would crash on it).
    pub fn add(&mut self, pred: &[u8], gt: &[u8], invalid: Option<&[u8]>) -> Result<()> {
        if pred.len() != gt.len() {
            bail!(invalid!(
                "prediction has {} voxels, ground truth {}",
                pred.len(),
                gt.len()
            ));
        }
        if let Some(inv) = invalid {
            if inv.len() != gt.len() {
                bail!(invalid!(
                    "invalid mask has {} voxels, ground truth {}",
                    inv.len(),
                    gt.len()
                ));
            }
        }
        for (i, (&p, &g)) in pred.iter().zip(gt).enumerate() {
            if g == IGNORE_LABEL || invalid.is_some_and(|inv| inv[i] != 0) {
                continue;
            }
            if p as usize >= NUM_CLASSES || g as usize >= NUM_CLASSES {
                bail!(invalid!(
                    "voxel {i}: prediction {p}, truth {g}; scored voxels must hold classes 0..{}",
                    NUM_CLASSES - 1
                ));
            }
            self.conf[p as usize][g as usize] += 1;
        }
        Ok(())
    }

    /// Adds another matrix (e.g. from a parallel worker).
    pub fn merge(&mut self, other: &Confusion) {
        for (row, orow) in self.conf.iter_mut().zip(&other.conf) {
            for (c, o) in row.iter_mut().zip(orow) {
                *c += o;
            }
        }
    }

    pub fn total(&self) -> u64 {
        self.conf.iter().flatten().sum()
    }

    /// Per-class IoU `tp / (tp + fp + fn + 1e-15)`.
    pub fn class_iou(&self) -> [f64; NUM_CLASSES] {
        let mut out = [0.0; NUM_CLASSES];
        for (c, o) in out.iter_mut().enumerate() {
            let tp = self.conf[c][c];
            let row: u64 = self.conf[c].iter().sum();
            let col: u64 = self.conf.iter().map(|r| r[c]).sum();
            let (fp, fn_) = (row - tp, col - tp);
            *o = tp as f64 / ((tp + fp + fn_) as f64 + IOU_EPS);
        }
        out
    }

    /// Mean IoU of classes 1..19; a class absent from both prediction and truth counts as 0.
    pub fn miou(&self) -> f64 {
        let iou = self.class_iou();
        iou[1..].iter().sum::<f64>() / (NUM_CLASSES - 1) as f64
    }

    /// Completion (occupied = class != 0) as `(iou, precision, recall)`.
    ///
    /// Precision and recall carry the reference's f32 epsilon, so they are 0 with nothing predicted /
    /// present. The reference IoU `tp / (total - conf[0][0])` has no epsilon and would be NaN when no voxel
    /// is occupied in either grid; we define it as 0 there.
    pub fn completion(&self) -> (f64, f64, f64) {
        let mut tp = 0u64;
        let mut pred_occ = 0u64;
        let mut gt_occ = 0u64;
        for (p, row) in self.conf.iter().enumerate() {
            for (g, &n) in row.iter().enumerate() {
                if p != 0 && g != 0 {
                    tp += n;
                }
                if p != 0 {
                    pred_occ += n;
                }
                if g != 0 {
                    gt_occ += n;
                }
            }
        }
        let union = self.total() - self.conf[0][0];
        let iou = if union == 0 {
            0.0
        } else {
            tp as f64 / union as f64
        };
        let precision = tp as f64 / (pred_occ as f64 + F32_EPS);
        let recall = tp as f64 / (gt_occ as f64 + F32_EPS);
        (iou, precision, recall)
    }

    pub fn report(&self) -> Report {
        let (iou_completion, precision, recall) = self.completion();
        let iou = self.class_iou();
        Report {
            iou_completion,
            precision,
            recall,
            miou: self.miou(),
            per_class: PerClass((1..NUM_CLASSES).map(|c| (CLASS_NAMES[c], iou[c])).collect()),
        }
    }
}

/// IoU per semantic class (1..19), in class order; serializes as a JSON object in that order.
#[derive(Clone, Debug, PartialEq)]
pub struct PerClass(pub Vec<(&'static str, f64)>);

impl Serialize for PerClass {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (name, v) in &self.0 {
            m.serialize_entry(name, v)?;
        }
        m.end()
    }
}

/// The scores of one evaluation, as `evaluate_completion.py` reports them (fractions, not percent).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Report {
    pub iou_completion: f64,
    pub precision: f64,
    pub recall: f64,
    pub miou: f64,
    pub per_class: PerClass,
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let line = "-".repeat(28);
        writeln!(f, "{line}")?;
        writeln!(f, "{:<18}{:>10}", "completion", "%")?;
        writeln!(f, "{line}")?;
        writeln!(f, "{:<18}{:>10.2}", "IoU", 100.0 * self.iou_completion)?;
        writeln!(f, "{:<18}{:>10.2}", "precision", 100.0 * self.precision)?;
        writeln!(f, "{:<18}{:>10.2}", "recall", 100.0 * self.recall)?;
        writeln!(f, "{line}")?;
        writeln!(f, "{:<18}{:>10}", "class", "IoU %")?;
        writeln!(f, "{line}")?;
        for (name, v) in &self.per_class.0 {
            writeln!(f, "{name:<18}{:>10.2}", 100.0 * v)?;
        }
        writeln!(f, "{line}")?;
        writeln!(f, "{:<18}{:>10.2}", "mIoU", 100.0 * self.miou)?;
        write!(f, "{line}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn hand_computed_confusion() {
        // 10 voxels; voxel 8 is ignore in truth, voxel 9 invalid.
        let gt = [0, 0, 1, 1, 1, 9, 9, 0, 255, 1];
        let pred = [0, 1, 1, 1, 9, 9, 0, 0, 1, 1];
        let inv = [0, 0, 0, 0, 0, 0, 0, 0, 0, 1];
        let mut c = Confusion::new();
        c.add(&pred, &gt, Some(&inv)).unwrap();
        assert_eq!(c.total(), 8);
        assert_eq!(c.conf[0][0], 2);
        assert_eq!(c.conf[1][0], 1);
        assert_eq!(c.conf[1][1], 2);
        assert_eq!(c.conf[9][1], 1);
        assert_eq!(c.conf[9][9], 1);
        assert_eq!(c.conf[0][9], 1);
        let iou = c.class_iou();
        // car: tp 2, fp 1 (pred car on empty), fn 1 (car predicted road).
        assert!(close(iou[1], 2.0 / 4.0));
        // road: tp 1, fp 1, fn 1.
        assert!(close(iou[9], 1.0 / 3.0));
        // empty: tp 2, fp 1, fn 1.
        assert!(close(iou[0], 2.0 / 4.0));
        // Absent classes (2..8, 10..19) count as 0 in the mean over 19.
        assert!(close(c.miou(), (0.5 + 1.0 / 3.0) / 19.0));
        // Completion: tp = conf[1:,1:] = 4; fp = conf[1:,0] = 1; fn = conf[0,1:] = 1.
        let (ciou, p, r) = c.completion();
        assert!(close(ciou, 4.0 / 6.0));
        assert!((p - 4.0 / 5.0).abs() < 1e-6 && p < 0.8);
        assert!((r - 4.0 / 5.0).abs() < 1e-6);
        let rep = c.report();
        assert_eq!(rep.per_class.0.len(), 19);
        assert_eq!(rep.per_class.0[0].0, "car");
        let json = serde_json::to_value(&rep).unwrap();
        assert!(close(
            json["per_class"]["road"].as_f64().unwrap(),
            1.0 / 3.0
        ));
        assert!(close(json["miou"].as_f64().unwrap(), rep.miou));
        assert!(rep.to_string().contains("traffic-sign"));
    }

    #[test]
    fn merge_equals_joint_accumulation() {
        let (g1, p1) = ([0u8, 3, 3, 0], [3u8, 3, 0, 0]);
        let (g2, p2) = ([5u8, 5, 0], [5u8, 0, 5]);
        let mut a = Confusion::new();
        a.add(&p1, &g1, None).unwrap();
        let mut b = Confusion::new();
        b.add(&p2, &g2, None).unwrap();
        let mut joint = Confusion::new();
        joint.add(&p1, &g1, None).unwrap();
        joint.add(&p2, &g2, None).unwrap();
        a.merge(&b);
        assert_eq!(a, joint);
        assert_eq!(a.total(), 7);
    }

    #[test]
    fn degenerate_and_bad_inputs() {
        // All empty: completion IoU defined as 0 (reference: NaN), precision/recall 0.
        let mut c = Confusion::new();
        c.add(&[0, 0], &[0, 0], None).unwrap();
        assert_eq!(c.completion(), (0.0, 0.0, 0.0));
        assert_eq!(c.miou(), 0.0);
        assert!(c.add(&[20], &[0], None).is_err());
        assert!(c.add(&[0], &[0, 0], None).is_err());
        assert!(c.add(&[0, 0], &[0, 0], Some(&[0])).is_err());
        // An unscored voxel may hold anything.
        c.add(&[255], &[255], None).unwrap();
    }
}
