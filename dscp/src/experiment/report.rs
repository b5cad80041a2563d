//! The tables and verdicts of `report.md`.

use super::{mean_sd, sweep_methods, Member, Method, Optimum, Part, Settings, Summary};
use std::fmt::Write as _;

/// The sweep's tables, one per method, and the winners (highest mean final J).
pub(super) fn sweep_report(s: &mut String, p: &Part, mut settings: Settings) -> Settings {
    let _ = writeln!(
        s,
        "## Step sizes (sweep, kappa_p = 2 for DSCP; the same environment steps for every method)\n"
    );
    let families: Vec<String> = {
        let mut f: Vec<String> = p.keys().map(|k| k.0.clone()).collect();
        f.dedup();
        f
    };
    for f in families {
        let rows: Vec<(&String, &Summary)> = p
            .iter()
            .filter(|(k, _)| k.0 == f)
            .map(|(k, v)| (&k.1, v))
            .collect();
        let best = rows
            .iter()
            .max_by(|x, y| x.1.final_j.0.total_cmp(&y.1.final_j.0))
            .map(|x| x.0.clone())
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "**{f}** (best: {best})\n\n| setting | final J (mean +- sd) | fraction of J* - J(0) | seeds reaching 95% |\n|---|---|---|---|"
        );
        for (setting, v) in &rows {
            let _ = writeln!(
                s,
                "| {setting}{} | {:.4} +- {:.4} | {:.1}% | {}/{} |",
                if **setting == best { " (best)" } else { "" },
                v.final_j.0,
                v.final_j.1,
                100.0 * v.fraction,
                v.reached,
                v.runs.len()
            );
        }
        let _ = writeln!(s);
        let winner = sweep_methods()
            .into_iter()
            .find(|m| m.family() == f && m.setting() == best);
        match winner {
            Some(Method::Dscp { variant, step, .. }) => settings.set_step(variant, step),
            Some(Method::Sac { actor, critic }) => settings.sac = (actor, critic),
            Some(Method::Dpg { actor, critic }) => settings.dpg = (actor, critic),
            None => {}
        }
    }
    settings
}

pub(super) fn main_table(s: &mut String, p: &Part, reference: &[(f64, f64)], ref_steps: u64) {
    let _ = writeln!(
        s,
        "## Methods at their settings\n\n| method | setting | final J (mean +- sd) | fraction of J* - J(0) | iterations to 95% of the final improvement | seeds reaching 95% of J* - J(0) | iterations / environment steps to it (mean of those) |\n|---|---|---|---|---|---|---|"
    );
    for ((f, setting), v) in p {
        let _ = writeln!(
            s,
            "| {f} | {setting} | {:.4} +- {:.4} | {:.1}% | {:.0} +- {:.0} | {}/{} | {} |",
            v.final_j.0,
            v.final_j.1,
            100.0 * v.fraction,
            v.t95_final.0,
            v.t95_final.1,
            v.reached,
            v.runs.len(),
            if v.reached > 0 {
                format!("{:.0} / {:.0}", v.t95_star, v.steps95_star)
            } else {
                "-".into()
            }
        );
    }
    if let Some(&(_, j)) = reference.last() {
        let _ = writeln!(
            s,
            "| exact ascent (reference) | {ref_steps} steps of eta = 1 | {j:.4} | | | | |"
        );
    }
    let _ = writeln!(s);
}

pub(super) fn claims(s: &mut String, p: &Part, comparison: bool, ablation: bool) {
    let get = |f: &str| p.iter().find(|(k, _)| k.0 == f).map(|(_, v)| v);
    let j = |f: &str| get(f).map_or(f64::NAN, |v| v.final_j.0);
    let t = |f: &str| get(f).map_or(f64::NAN, |v| v.t95_final.0);
    let _ = writeln!(s, "## Claims\n");
    if comparison {
        let (d, sa, dp) = (j("DSCP kappa_p=2"), j("SAC"), j("DPG"));
        let ok = d > sa && d > dp;
        let _ = writeln!(
            s,
            "1. **DSCP (kappa_p = 2) beats SAC and DPG in J, converging faster.** Final J (each at its best swept setting): DSCP {d:.4}, DSCP-VR {:.4}, SAC {sa:.4}, DPG {dp:.4}; \
             95% of the final improvement at {:.0} (DSCP), {:.0} (SAC), {:.0} (DPG) iterations. **{}**\n",
            j("DSCP-VR kappa_p=2"),
            t("DSCP kappa_p=2"),
            t("SAC"),
            t("DPG"),
            if ok { "Reproduced (in final J)." } else { "Not reproduced: DSCP's final J is not above both baselines'." }
        );
        best_variant(s, p);
        if let Some(v) = get("DSCP kappa_p=2") {
            let runs = &v.runs;
            let err_first = mean_sd(&runs.iter().map(|r| r[1][3]).collect::<Vec<_>>()).0;
            let err_peak = mean_sd(
                &runs
                    .iter()
                    .map(|r| r.iter().map(|x| x[3]).fold(0.0, f64::max))
                    .collect::<Vec<_>>(),
            )
            .0;
            let err_last = mean_sd(&runs.iter().map(|r| r[r.len() - 1][3]).collect::<Vec<_>>()).0;
            let _ = writeln!(
                s,
                "2. **The estimation error goes to 0.** DSCP, mean over seeds: {err_first:.3e} at the first evaluation, peak {err_peak:.3e}, {err_last:.3e} at the end ({:.1}% of the peak). **{}**\n",
                100.0 * err_last / err_peak,
                if err_last < 0.2 * err_peak { "Reproduced (decays toward 0; with eta_t = a/(b+t) it shrinks like the steps)." } else { "Not reproduced: the error does not decay by 5x." }
            );
        }
        for f in ["DSCP kappa_p=2", "DSCP-VR kappa_p=2"] {
            if let Some(v) = get(f) {
                let runs = &v.runs;
                let g_first = mean_sd(&runs.iter().map(|r| r[0][2]).collect::<Vec<_>>()).0;
                let g_last = mean_sd(&runs.iter().map(|r| r[r.len() - 1][2]).collect::<Vec<_>>()).0;
                let _ = writeln!(
                    s,
                    "3. **||grad J(theta_t)|| goes to 0** ({f}). Mean over seeds: {g_first:.3e} at theta = 0, {g_last:.3e} at the end ({:.1}%). **{}**\n",
                    100.0 * g_last / g_first,
                    if g_last < 0.25 * g_first { "Reproduced (it falls by more than 4x)." } else { "Not reproduced within this many iterations: it falls by less than 4x." }
                );
            }
        }
    }
    if ablation {
        for prefix in ["DSCP", "DSCP-VR", "DSCP-ES-VR"] {
            let f = |kp: u32| format!("{prefix} kappa_p={kp}");
            let (t0, t1, t2) = (t(&f(0)), t(&f(1)), t(&f(2)));
            let _ = writeln!(
                s,
                "4. **kappa_p = 0, 1, 2 stabilise at about 5.6e3, 1.2e4, 2.0e4 iterations** ({prefix}). Measured (95% of the final improvement): {t0:.0}, {t1:.0}, {t2:.0}. **{}**\n",
                if t0 < t1 && t1 < t2 { "Reproduced in order (larger kappa_p, later)." } else { "Not reproduced: the order differs." }
            );
            let (j0, j1, j2) = (j(&f(0)), j(&f(1)), j(&f(2)));
            let _ = writeln!(
                s,
                "5. **Steady-state J improves with kappa_p, much from 0 to 1, little from 1 to 2** ({prefix}). Final J: {j0:.4}, {j1:.4}, {j2:.4} (gains {:.4} and {:.4}). **{}**\n",
                j1 - j0,
                j2 - j1,
                if j1 > j0 && j2 >= j1 - 0.02 && (j1 - j0) > (j2 - j1) { "Reproduced." } else { "Not reproduced as stated." }
            );
        }
    }
}

/// The DSCP variant (kappa_p = 2) with the highest mean final J against DPG and SAC: final
/// fraction, seeds reaching 95% of J* - J(0) and the environment steps they took.
fn best_variant(s: &mut String, p: &Part) {
    let best = p
        .iter()
        .filter(|(k, _)| k.0.starts_with("DSCP") && k.0.ends_with("kappa_p=2"))
        .max_by(|x, y| x.1.final_j.0.total_cmp(&y.1.final_j.0));
    let Some(((f, setting), v)) = best else {
        return;
    };
    let line = |name: &str, v: &Summary| {
        format!(
            "{name} {:.1}% ({}/{} seeds reach 95%{})",
            100.0 * v.fraction,
            v.reached,
            v.runs.len(),
            if v.reached > 0 {
                format!(", after {:.0} environment steps on average", v.steps95_star)
            } else {
                String::new()
            }
        )
    };
    let mut parts = vec![line(&format!("{f} ({setting})"), v)];
    let mut beats = Vec::new();
    for other in ["DPG", "SAC"] {
        if let Some((_, o)) = p.iter().find(|(k, _)| k.0 == other) {
            parts.push(line(other, o));
            let all_reach = v.reached == v.runs.len();
            let faster = o.reached == 0 || (all_reach && v.steps95_star < o.steps95_star);
            beats.push(format!(
                "{} {other} in final J and {} in environment steps to 95%",
                if v.fraction >= o.fraction {
                    "at or above"
                } else {
                    "below"
                },
                if all_reach && faster {
                    "faster"
                } else {
                    "not faster"
                }
            ));
        }
    }
    let _ = writeln!(
        s,
        "1b. **The best DSCP variant of this repository (beyond the paper) against the baselines.** Fraction of J* - J(0): {}. **It is {}.**\n",
        parts.join("; "),
        beats.join("; ")
    );
}

/// The ranking on scenarios the step sizes were not swept on: each method at the paper
/// scenario's settings, by mean final J.
pub(super) fn transfer_report(s: &mut String, rows: &[(String, Optimum, Part)], seeds: u64) {
    let _ = writeln!(
        s,
        "## The ranking on scenarios that were not tuned on\n\nEach method at the setting the sweep chose on the paper scenario, {seeds} seeds, same iterations. J* is the optimum of the kappa_p = 2 policy class (the class of the DSCP rows; SAC and DPG run independent policies, kappa_p = 0), by the same exact ascent.\n"
    );
    for (name, o, p) in rows {
        let mut ranked: Vec<(&(String, String), &Summary)> = p.iter().collect();
        ranked.sort_by(|x, y| y.1.final_j.0.total_cmp(&x.1.final_j.0));
        let _ = writeln!(
            s,
            "**{name}**: J(0) = {:.5}, J* = {:.5} ({} ascent steps{}).\n\n| rank | method | setting | final J (mean +- sd) | fraction of J* - J(0) | seeds reaching 95% | environment steps to it (mean of those) |\n|---|---|---|---|---|---|---|",
            o.j0,
            o.j_star,
            o.steps,
            if o.converged { "" } else { ", not converged" }
        );
        for (rank, ((f, setting), v)) in ranked.iter().enumerate() {
            let _ = writeln!(
                s,
                "| {} | {f} | {setting} | {:.4} +- {:.4} | {:.1}% | {}/{} | {} |",
                rank + 1,
                v.final_j.0,
                v.final_j.1,
                100.0 * v.fraction,
                v.reached,
                v.runs.len(),
                if v.reached > 0 {
                    format!("{:.0}", v.steps95_star)
                } else {
                    "-".into()
                }
            );
        }
        let order: Vec<&str> = ranked.iter().map(|(k, _)| k.0.as_str()).collect();
        let _ = writeln!(s, "\nRanking by final J: {}.\n", order.join(" > "));
    }
}

/// The one-hot class against a coarse feature class (`features`): J* of each class, and what
/// the recommended DSCP and DPG reach in each, at the same iterations and at the same
/// environment steps. `one_hot` is the optimum of the tables (kappa_p = 2), against which
/// both classes' fractions are also given.
pub(super) fn features_report(
    s: &mut String,
    rows: &[(String, usize, Optimum, Part)],
    one_hot: Optimum,
    seeds: u64,
) {
    let _ = writeln!(
        s,
        "## Policies over features: the table against a coarse class\n\n\
         The same scenario with the policies reading the states through a feature map \
         (`\"features\"`; docs/FEATURES.md). J* is each class's optimum \
         (kappa_p = 2, exact ascent from theta = 0); \"of own J*\" is (J - J(0)) / (J*_class - J(0)), \
         \"of the table's J*\" is (J - J(0)) / (J*_one_hot - J(0)). {seeds} seeds; the paper's \
         DSCP, the recommended DSCP (every step, reward profiles, Adam) and DPG at their \
         settings above. \"95%\": the seeds that reached 95% of their own class's J* - J(0), and \
         the environment steps they took (mean). \"J at E steps\" reads each run at the last \
         evaluation within E environment steps, E the fewest any run of the section used in \
         all, so that the methods are compared at the same environment steps.\n"
    );
    let budget = rows
        .iter()
        .flat_map(|(_, _, _, p)| p.values())
        .flat_map(|v| v.runs.iter().map(|r| r[r.len() - 1][4]))
        .fold(f64::INFINITY, f64::min);
    let _ = writeln!(
        s,
        "| class | d = F x |A| | J* | of the table's J* | method | final J (mean +- sd) | of own J* | of the table's J* | 95% (env steps) | J at E = {budget:.0} steps |\n|---|---|---|---|---|---|---|---|---|---|"
    );
    let of = |j: f64, o: &Optimum| 100.0 * (j - o.j0) / (o.j_star - o.j0);
    for (name, d, o, p) in rows {
        for ((f, _), v) in p {
            let at_budget: Vec<f64> = v
                .runs
                .iter()
                .map(|r| {
                    r.iter()
                        .take_while(|x| x[4] <= budget)
                        .last()
                        .map_or(f64::NAN, |x| x[1])
                })
                .collect();
            let (jb, jb_sd) = mean_sd(&at_budget);
            let _ = writeln!(
                s,
                "| {} | {d} | {:.5} | {:.1}% | {f} | {:.4} +- {:.4} | {:.1}% | {:.1}% | {}/{}{} | {jb:.4} +- {jb_sd:.4} |",
                name.trim_start_matches("features "),
                o.j_star,
                of(o.j_star, &one_hot),
                v.final_j.0,
                v.final_j.1,
                of(v.final_j.0, o),
                of(v.final_j.0, &one_hot),
                v.reached,
                v.runs.len(),
                if v.reached > 0 {
                    format!(" ({:.0})", v.steps95_star)
                } else {
                    String::new()
                },
            );
        }
    }
    let (table, coarse) = match rows {
        [t, c, ..] => (t, c),
        _ => return,
    };
    let gap = table.2.j_star - coarse.2.j_star;
    let _ = writeln!(
        s,
        "\nThe coarse class `{}` has d = {} against the table's {}; its optimum is {} the table's by {:.4} \
         ({:.1}% of J* - J(0)): {}.",
        coarse.0.trim_start_matches("features "),
        coarse.1,
        table.1,
        if gap > 0.0 { "below" } else { "at or above" },
        gap.abs(),
        100.0 * gap.abs() / (one_hot.j_star - one_hot.j0),
        if gap > 1e-6 {
            "what the features cannot tell apart costs that much at best"
        } else {
            "the features lose nothing the optimum needs"
        }
    );
    for (f, _) in table.3.keys() {
        let get = |p: &Part| p.iter().find(|(k, _)| &k.0 == f).map(|(_, v)| v.final_j.0);
        if let (Some(a), Some(b)) = (get(&table.3), get(&coarse.3)) {
            let _ = writeln!(
                s,
                "- {f}: final J {a:.4} with the table, {b:.4} with `{}`: the coarse class {} by {:.4}.",
                coarse.0.trim_start_matches("features "),
                if b > a { "generalises ahead" } else { "ends behind" },
                (b - a).abs()
            );
        }
    }
    let _ = writeln!(s);
}

/// Claims 4 and 5 across the family: per scenario and estimator, final J and iterations to
/// 95% of the final improvement for kappa_p = 0, 1, 2, and a verdict: coupling helps where
/// kappa_p = 1 or 2 ends above kappa_p = 0 by more than twice the standard error of the
/// difference of the seed means.
pub(super) fn family_report(s: &mut String, rows: &[(&Member, Optimum, Part)], seeds: u64) {
    let _ = writeln!(
        s,
        "## Claims 4 and 5 across a family of scenarios\n\n\
         The paper map and network with collision weight w_c and self weight w_self changed; {seeds} seeds per cell; \
         DSCP (the paper's estimator) and DSCP-VR (reward-profile baselines) at the settings above. \
         Cells: final J mean +- sd (iterations to 95% of the final improvement). Verdict: \"helps\" where \
         kappa_p = 1 or 2 ends above kappa_p = 0 by more than 2 standard errors of the difference, \"hurts\" \
         where below by as much, otherwise \"no difference\".\n\n\
         | w_c | w_self | J(0) | J* (kappa_p=2) | estimator | kappa_p = 0 | kappa_p = 1 | kappa_p = 2 | claim 4 order (t0 < t1 < t2) | verdict |\n|---|---|---|---|---|---|---|---|---|---|"
    );
    for (m, o, p) in rows {
        let (w_c, w_self) = (m.w_c, m.w_self);
        for prefix in ["DSCP", "DSCP-VR"] {
            let get = |kp: u32| {
                p.iter()
                    .find(|(k, _)| k.0 == format!("{prefix} kappa_p={kp}"))
                    .map(|(_, v)| v)
            };
            let cell = |kp: u32| {
                get(kp).map_or("-".to_string(), |v| {
                    format!(
                        "{:.4} +- {:.4} ({:.0})",
                        v.final_j.0, v.final_j.1, v.t95_final.0
                    )
                })
            };
            let verdict = match get(0) {
                None => "-".to_string(),
                Some(v0) => {
                    let mut parts = Vec::new();
                    for kp in [1, 2] {
                        if let Some(v) = get(kp) {
                            let n = v.runs.len().max(1) as f64;
                            let diff = v.final_j.0 - v0.final_j.0;
                            let se = ((v.final_j.1.powi(2) + v0.final_j.1.powi(2)) / n).sqrt();
                            let word = if diff > 2.0 * se {
                                "helps"
                            } else if diff < -2.0 * se {
                                "hurts"
                            } else {
                                "no difference"
                            };
                            parts.push(format!("kappa_p={kp}: {word} ({diff:+.4})"));
                        }
                    }
                    parts.join("; ")
                }
            };
            let order = match (get(0), get(1), get(2)) {
                (Some(a), Some(b), Some(c)) => {
                    if a.t95_final.0 < b.t95_final.0 && b.t95_final.0 < c.t95_final.0 {
                        "yes"
                    } else {
                        "no"
                    }
                }
                _ => "-",
            };
            let _ = writeln!(
                s,
                "| {w_c} | {w_self} | {:.4} | {:.4} | {prefix} | {} | {} | {} | {order} | {verdict} |",
                o.j0,
                o.j_star,
                cell(0),
                cell(1),
                cell(2)
            );
        }
    }
    let _ = writeln!(s);
}
