//! The SVG figures of the experiment (mean line, min-max band over seeds).

use super::{Optimum, Part, Rows};
use crate::plot::{line_chart, Chart, Series};
use std::path::Path;

/// Mean line and min-max band over seeds of column `col`, against column `x` (its mean over
/// seeds).
fn series(label: &str, runs: &[Rows], x: usize, col: usize) -> Series {
    let len = runs.iter().map(|r| r.len()).min().unwrap_or(0);
    let mut points = Vec::new();
    let mut band = Vec::new();
    for k in 0..len {
        let vals: Vec<f64> = runs.iter().map(|r| r[k][col]).collect();
        let xs = runs.iter().map(|r| r[k][x]).sum::<f64>() / runs.len() as f64;
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let (lo, hi) = vals
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        points.push((xs, mean));
        band.push((xs, lo, hi));
    }
    Series {
        name: label.to_string(),
        points,
        band: Some(band),
    }
}

pub(super) fn plots(
    out: &Path,
    p: &Part,
    reference: &[(f64, f64)],
    opt: Optimum,
    comparison: bool,
    ablation: bool,
) -> Result<(), String> {
    let pick = |families: &[&str], x: usize, col: usize| -> Vec<Series> {
        families
            .iter()
            .filter_map(|f| {
                p.iter()
                    .find(|(k, _)| k.0 == *f)
                    .map(|(k, v)| series(&format!("{} ({})", k.0, k.1), &v.runs, x, col))
            })
            .collect()
    };
    let j_star = vec![("J* (optimum of the policy class)".to_string(), opt.j_star)];
    if comparison {
        let methods = [
            "DSCP kappa_p=2",
            "DSCP-VR kappa_p=2",
            "DSCP-ES-VR kappa_p=2",
            "DSCP-ES-VR-Adam kappa_p=2",
            "SAC",
            "DPG",
        ];
        let mut s = pick(&methods, 0, 1);
        s.push(Series {
            name: "exact ascent, eta = 1 (x = ascent step)".into(),
            points: reference.to_vec(),
            band: None,
        });
        line_chart(
            &out.join("fig2_J.svg"),
            &Chart {
                title: "Fig. 2: J(theta_t), mean and min-max over seeds",
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: j_star.clone(),
                changes: vec![],
            },
            &s,
        )?;
        line_chart(
            &out.join("fig2_J_env_steps.svg"),
            &Chart {
                title: "Fig. 2 against environment steps (every method's lockstep steps)",
                x_label: "environment steps",
                y_label: "J",
                log_y: false,
                references: j_star.clone(),
                changes: vec![],
            },
            &pick(&methods, 4, 1),
        )?;
        let dscp = [
            "DSCP kappa_p=2",
            "DSCP-VR kappa_p=2",
            "DSCP-ES-VR kappa_p=2",
            "DSCP-ES-VR-Adam kappa_p=2",
        ];
        let without_zero = |mut s: Vec<Series>| {
            for x in &mut s {
                x.points.retain(|p| p.0 > 0.0);
                if let Some(b) = &mut x.band {
                    b.retain(|p| p.0 > 0.0);
                }
            }
            s
        };
        line_chart(
            &out.join("fig3a_estimation_error.svg"),
            &Chart {
                title: "Fig. 3a: (1/N^2) sum ||theta-hat^i_j - theta_j||, kappa_p = 2",
                x_label: "iteration t",
                y_label: "error",
                log_y: true,
                references: vec![],
                changes: vec![],
            },
            &without_zero(pick(&dscp, 0, 3)),
        )?;
        line_chart(
            &out.join("fig3b_grad_norm.svg"),
            &Chart {
                title: "Fig. 3b: ||grad J(theta_t)||, kappa_p = 2",
                x_label: "iteration t",
                y_label: "norm",
                log_y: true,
                references: vec![],
                changes: vec![],
            },
            &pick(&dscp, 0, 2),
        )?;
    }
    if ablation {
        line_chart(
            &out.join("fig4_ablation.svg"),
            &Chart {
                title: "Fig. 4: J(theta_t) for kappa_p = 0, 1, 2",
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: j_star,
                changes: vec![],
            },
            &pick(
                &[
                    "DSCP kappa_p=0",
                    "DSCP kappa_p=1",
                    "DSCP kappa_p=2",
                    "DSCP-VR kappa_p=0",
                    "DSCP-VR kappa_p=1",
                    "DSCP-VR kappa_p=2",
                    "DSCP-ES-VR kappa_p=0",
                    "DSCP-ES-VR kappa_p=1",
                    "DSCP-ES-VR kappa_p=2",
                ],
                0,
                1,
            ),
        )?;
    }
    Ok(())
}
