//! The nested choice of a setting per scale from the folds' sweeps, and its markdown report.

use super::sweep::FoldSweep;
use super::Setting;
use anyhow::{ensure, Result};
use lmsc_runtime::grid::Scale;
use lmsc_runtime::metrics::Confusion;
use serde::{Deserialize, Serialize};

/// The outcome for one scale: every fold's mIoU at every setting, and the nested choice.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ScaleChoice {
    pub scale: String,
    /// `[setting][fold]` 1:s mIoU and completion IoU, fractions.
    pub miou: Vec<Vec<f64>>,
    pub iou: Vec<Vec<f64>>,
    /// Per fold, the setting the other folds chose, and that fold's (IoU, mIoU) with it.
    pub nested_setting: Vec<Setting>,
    pub nested: Vec<(f64, f64)>,
    /// The setting all folds together score best with: what the shipped model gets.
    pub chosen: Setting,
    /// Per-class IoU (classes 1..19) pooled over every fold's frames, unadjusted and at `chosen`.
    pub class_iou_before: Vec<f64>,
    pub class_iou_chosen: Vec<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// The index of the best mean over `folds` among the settings `among` keeps (first wins a tie:
/// smaller tau, then smaller floor, then the empty shift in [`EMPTIES`](super::EMPTIES)' order).
fn best(
    miou: &[Vec<f64>],
    folds: impl Fn(usize) -> bool + Copy,
    among: impl Fn(usize) -> bool,
) -> usize {
    let mut best = (0, f64::NEG_INFINITY);
    for (t, row) in miou.iter().enumerate().filter(|(t, _)| among(*t)) {
        let m = mean(
            row.iter()
                .enumerate()
                .filter(|(f, _)| folds(*f))
                .map(|(_, x)| *x),
        );
        if m > best.1 + 1e-12 {
            best = (t, m);
        }
    }
    best.0
}

/// Nested choice of a setting for every scale from the folds' sweeps (`settings` as swept).
pub fn choose(
    sweeps: &[FoldSweep],
    settings: &[Setting],
    scales: &[Scale],
) -> Result<Vec<ScaleChoice>> {
    ensure!(
        sweeps.len() >= 2,
        "a nested choice needs at least two folds"
    );
    let k = sweeps.len();
    scales
        .iter()
        .enumerate()
        .map(|(si, scale)| {
            let stat = |f: fn(&Confusion) -> f64| -> Vec<Vec<f64>> {
                (0..settings.len())
                    .map(|t| sweeps.iter().map(|s| f(&s.confusions[t][si])).collect())
                    .collect()
            };
            let miou = stat(Confusion::miou);
            let iou = stat(|c| c.completion().0);
            let (mut nested_setting, mut nested) = (Vec::new(), Vec::new());
            for f in 0..k {
                let t = best(&miou, |g| g != f, |_| true);
                nested_setting.push(settings[t]);
                nested.push((iou[t][f], miou[t][f]));
            }
            let chosen = best(&miou, |_| true, |_| true);
            let pooled = |t: usize| {
                let mut c = Confusion::new();
                for s in sweeps {
                    c.merge(&s.confusions[t][si]);
                }
                c.class_iou()[1..].to_vec()
            };
            let none = settings
                .iter()
                .position(|s| *s == Setting::NONE)
                .unwrap_or(0);
            Ok(ScaleChoice {
                scale: scale.name().to_string(),
                chosen: settings[chosen],
                class_iou_before: pooled(none),
                class_iou_chosen: pooled(chosen),
                miou,
                iou,
                nested_setting,
                nested,
            })
        })
        .collect()
}

/// Markdown: mean IoU / mIoU over folds at each setting (rows) per scale (columns), the nested figure
/// and the shipped setting; then 1:1's per-class IoU without and with its shipped setting.
pub fn markdown(choices: &[ScaleChoice], settings: &[Setting]) -> String {
    let pct = |v: &[f64]| 100.0 * mean(v.iter().copied());
    let scale = |c: &ScaleChoice| format!("1:{}", c.scale.trim_start_matches("1_"));
    let mut s = String::from("| setting |");
    for c in choices {
        s += &format!(" {} |", scale(c));
    }
    s += "\n|---|";
    s += &"---|".repeat(choices.len());
    s += "\n";
    let cell = |c: &ScaleChoice, t: usize| {
        let mark = if c.chosen == settings[t] { "*" } else { "" };
        format!("{mark}{:.1} / {:.1}{mark}", pct(&c.iou[t]), pct(&c.miou[t]))
    };
    for (t, setting) in settings.iter().enumerate() {
        if setting.empty != 0.0 {
            continue;
        }
        s += &format!("| {setting} |");
        for c in choices {
            s += &format!(" {} |", cell(c, t));
        }
        s += "\n";
    }
    // The empty shift's axis: per shift, the best (tau, floor) with it.
    let mut empties: Vec<f64> = Vec::new();
    for e in settings.iter().map(|x| x.empty) {
        if !empties.contains(&e) {
            empties.push(e);
        }
    }
    if empties.len() > 1 {
        s += "| *each empty shift with its best tau and floor:* |";
        s += &" |".repeat(choices.len());
        s += "\n";
        for e in empties {
            s += &format!("| empty {e:+} |");
            for c in choices {
                let t = best(&c.miou, |_| true, |t| settings[t].empty == e);
                let o = settings[t].occupied_only();
                s += &format!(" {} ({o}) |", cell(c, t));
            }
            s += "\n";
        }
    }
    s += "| **nested** (each fold with the others' choice) |";
    for c in choices {
        let ni: Vec<f64> = c.nested.iter().map(|x| x.0).collect();
        let nm: Vec<f64> = c.nested.iter().map(|x| x.1).collect();
        s += &format!(" **{:.1} / {:.1}** |", pct(&ni), pct(&nm));
    }
    s += "\n\n*: the setting all folds chose, which the shipped heads carry. Per fold, the others chose:\n\n";
    for c in choices {
        let per: Vec<String> = c.nested_setting.iter().map(|t| format!("({t})")).collect();
        s += &format!("- {}: {}\n", scale(c), per.join(", "));
    }
    if let Some(c) = choices.first() {
        s += &format!(
            "\n{} per-class IoU, %, pooled over the folds' frames, without and with the shipped {} \
             (classes at 0 in both left out):\n\n| class | tau 0 | {} |\n|---|---|---|\n",
            scale(c),
            c.chosen,
            c.chosen
        );
        for (k, (b, a)) in c
            .class_iou_before
            .iter()
            .zip(&c.class_iou_chosen)
            .enumerate()
        {
            if *b > 0.0 || *a > 0.0 {
                s += &format!(
                    "| {} | {:.1} | {:.1} |\n",
                    lmsc_runtime::labels::CLASS_NAMES[k + 1],
                    100.0 * b,
                    100.0 * a
                );
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_choice_never_uses_the_folds_own_score() {
        // Fold 0 alone prefers tau index 1; folds 1 and 2 prefer index 0.
        let conf = |miou_class1: bool| {
            let mut c = Confusion::new();
            let (p, g): (Vec<u8>, Vec<u8>) = if miou_class1 {
                (vec![1, 1], vec![1, 1])
            } else {
                (vec![0, 1], vec![1, 1])
            };
            c.add(&p, &g, None).unwrap();
            c
        };
        let sweeps: Vec<FoldSweep> = (0..3)
            .map(|f| FoldSweep {
                fold: f + 1,
                confusions: vec![vec![conf(f != 0)], vec![conf(f == 0)]],
            })
            .collect();
        let settings = [
            Setting::NONE,
            Setting {
                tau: 0.5,
                floor: 1e-3,
                empty: 0.0,
            },
        ];
        let ch = choose(&sweeps, &settings, &[Scale::S1_1]).unwrap();
        assert_eq!(ch[0].nested_setting, vec![Setting::NONE; 3]);
        assert_eq!(ch[0].chosen, Setting::NONE);
        // Fold 0 is scored with tau 0, where it is worse than with its own favourite.
        assert!(ch[0].nested[0].1 < ch[0].miou[1][0]);
        let md = markdown(&ch, &settings);
        assert!(md.contains("| 1:1 |") && md.contains("| car |"), "{md}");
        assert!(md.contains("| tau 0.5, floor 1e-3 |"), "{md}");
        assert!(
            !md.contains("| road |"),
            "classes at 0 both ways are left out: {md}"
        );
    }
}
