//! What the job prints at its end: stage times, the protocol's 1:1 means beside the simulation-only
//! baseline, and where the card, graphs, run and prediction are.

use super::{Outcome, PipelineArgs};
use std::path::Path;
use std::time::Instant;

/// The closing summary; `models` holds the graphs, `pred` the runtime's prediction.
pub(super) fn summary(
    a: &PipelineArgs,
    o: &Outcome,
    models: &Path,
    pred: &Path,
    t0: Instant,
) -> String {
    let mut s = format!(
        "\nDone in {:.1} min.\n\n",
        t0.elapsed().as_secs_f64() / 60.0
    );
    s += &o.stages;
    if let Some(p) = o.real.as_ref().and_then(|r| r.protocol.as_ref()) {
        let (iou, miou) = p.mean_1_1();
        s += &format!(
            "\nreal-data protocol ({} folds by sequence), 1:1 mean over folds: IoU {:.1}, mIoU {:.1}\n",
            p.folds.len(),
            100.0 * iou,
            100.0 * miou
        );
        if let Some(b) = o.real.as_ref().and_then(|r| r.baseline.as_ref()) {
            let (iou, miou) = b.mean_1_1();
            s += &format!(
                "simulation-only weights on the same frames:             IoU {:.1}, mIoU {:.1}\n",
                100.0 * iou,
                100.0 * miou
            );
        }
    }
    s += &format!(
        "\nmodel card  {0}/MODEL_CARD.md\ngraphs      {0}/lmsc_1_{{1,2,4,8}}.onnx\nrun         {1}\nprediction  {2}\n",
        models.display(),
        a.run.display(),
        pred.display()
    );
    s += &if a.install {
        format!(
            "installed   {} now holds these graphs and card\n",
            a.models.display()
        )
    } else {
        format!(
            "{} is untouched; rerun with --install to replace it with these graphs\n",
            a.models.display()
        )
    };
    s
}
