//! `RESULTS.md`: the tables in the paper's form (best in bold), the ablations, the runtimes and
//! an automatic list of where SPACER loses.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::methods::MethodId;
use crate::question::Question;
use crate::records::{ClassShare, EvalResults, Q2Record, Runtimes, SetSummary};
use crate::settings::{RANDOM_MIN_SHARE, RANDOM_SETTING, RANDOM_STRENGTHS};

/// How the run was set up, for the report's header.
#[derive(Debug, Clone)]
pub(crate) struct RunSettings {
    /// The command that reproduces the run.
    pub command: String,
    /// Working resolution.
    pub max_side: u32,
    /// Planning grid side.
    pub plan_max_side: usize,
    /// Lattice headings.
    pub n_headings: usize,
    /// Per-cell length cost.
    pub cost_per_cell: f64,
    /// Deployments per image and strength.
    pub pairs_per_image: usize,
    /// Q2 strengths.
    pub q2_strengths: Vec<f32>,
    /// Click patch side.
    pub patch_px: u32,
}

fn mean(v: &[f64]) -> Option<f64> {
    let finite: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    (!finite.is_empty()).then(|| finite.iter().sum::<f64>() / finite.len() as f64)
}

/// Formats a table cell, bold when it is the column's best.
fn cell(v: Option<f64>, best: Option<f64>, digits: usize) -> String {
    match v {
        None => "n/a".into(),
        Some(x) => {
            let s = format!("{x:.digits$}");
            match best {
                Some(b) if format!("{b:.digits$}") == s => format!("**{s}**"),
                _ => s,
            }
        }
    }
}

fn best_of(values: &[(MethodId, Option<f64>)]) -> Option<f64> {
    values
        .iter()
        .filter(|(m, _)| *m != MethodId::Oracle)
        .filter_map(|(_, v)| *v)
        .fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.min(x))))
}

/// The methods that appear in the records, in table order.
fn methods_present(r: &EvalResults) -> Vec<MethodId> {
    MethodId::ALL
        .into_iter()
        .filter(|m| r.q1.iter().any(|q| q.method == *m) || r.q2.iter().any(|q| q.method == *m))
        .collect()
}

/// Renders the whole report; the runtimes table only when `rt` is given.
pub(crate) fn render_markdown(r: &EvalResults, rt: Option<&Runtimes>, s: &RunSettings) -> String {
    let mut md = String::new();
    let methods = methods_present(r);
    header_section(&mut md, r, s);
    missing_section(&mut md, r);
    q1_section(&mut md, r, &methods);
    q2_section(&mut md, r, &methods);
    if r.questions.contains(&Question::Q3) {
        q3_section(&mut md, r);
    }
    if let Some(rt) = rt {
        runtimes_section(&mut md, r, rt);
    }
    losses_section(&mut md, r, &methods);
    figures_section(&mut md, r);
    md
}

/// The title, the command that reproduces the run and the run's settings.
fn header_section(md: &mut String, r: &EvalResults, s: &RunSettings) {
    let _ = writeln!(md, "# SPACER evaluation results\n");
    let _ = writeln!(
        md,
        "Produced by `{}`{}{}. Everything below except the runtimes is deterministic for the \
         seed; every raw number is in `results.json`, the timings in `runtimes.json`. How the \
         data, settings, operators and baselines are built: `docs/EVAL.md`.\n",
        s.command,
        if r.quick {
            " (**quick smoke run: a handful of images, not the full evaluation**)"
        } else {
            ""
        },
        if r.questions.len() < Question::ALL.len() {
            let names: Vec<&str> = r.questions.iter().map(|q| q.name()).collect();
            format!(" (questions {} only)", names.join(", "))
        } else {
            String::new()
        }
    );
    let _ = writeln!(
        md,
        "- SPACER (context-anchored) checkpoint: {}; paper network checkpoint: {}\n- Bradley-Terry beta: {}\n- Working resolution: longest side {} px; \
         click patches {} px\n- Planning: {}-heading lattice A* on grids of at most {} cells per side, \
         length cost {} per cell, {} start/goal pair(s) per image and strength, strengths of the swept \
         pair {:?}\n- `*`: the method is given more information than SPACER (true class costs); the \
         oracle is a bound, not a competitor, and is left out of the bold.\n",
        r.anchor.as_deref().unwrap_or("**none** (SPACER rows missing)"),
        r.checkpoint.as_deref().unwrap_or("**none** (paper network rows missing)"),
        r.beta,
        s.max_side,
        s.patch_px,
        s.n_headings,
        s.plan_max_side,
        s.cost_per_cell,
        s.pairs_per_image,
        s.q2_strengths
    );
}

/// The methods and ablations that could not run, and why.
fn missing_section(md: &mut String, r: &EvalResults) {
    if !r.missing.is_empty() || !r.missing_ablations.is_empty() {
        let _ = writeln!(md, "## Missing\n");
        for (m, why) in &r.missing {
            let _ = writeln!(md, "- {}: {}", m.label(), why);
        }
        for why in &r.missing_ablations {
            let _ = writeln!(md, "- Ablation {why}");
        }
        let _ = writeln!(md);
    }
}

/// Q1: how the settings are built, then one table per set.
fn q1_section(md: &mut String, r: &EvalResults, methods: &[MethodId]) {
    let _ = writeln!(
        md,
        "## Q1: costmap accuracy (MAE after min/max normalisation, lower is better)\n"
    );
    let _ = writeln!(
        md,
        "Total MAE is the mean over images of each costmap's MAE; class MAE is over all pixels of \
         that class in the set. Columns: the three most frequent classes of the set. Settings: the \
         set's fixed orderings, then `{RANDOM_SETTING}`, {} random orderings per image (seeded \
         permutations of the classes with at least {:.0}% of the image's labelled pixels, each \
         adjacent pair's strength uniform in [{:.2}, {:.2}]; the other classes' pixels are left \
         out of those rows), so that no prior about which terrain is cheap can stand in for the \
         context.\n",
        r.random_orderings,
        100.0 * RANDOM_MIN_SHARE,
        RANDOM_STRENGTHS.start(),
        RANDOM_STRENGTHS.end()
    );
    for set in &r.sets {
        q1_set_table(md, r, set, methods);
    }
}

/// Q1 on one set: its class distribution, its orderings' costs and its table (total MAE and
/// the MAE of its three most frequent classes, per setting and method).
fn q1_set_table(md: &mut String, r: &EvalResults, set: &SetSummary, methods: &[MethodId]) {
    let top: Vec<_> = set.classes.iter().take(3).collect();
    let _ = writeln!(md, "### {} ({} images)\n", set.name, set.images.len());
    let shares: Vec<String> = set
        .classes
        .iter()
        .map(|c| format!("{} {:.0}%", c.name, 100.0 * c.fraction))
        .collect();
    let _ = writeln!(md, "Class distribution: {}.\n", shares.join(", "));
    for (p, costs) in &set.q1_costs {
        let list: Vec<String> = costs.iter().map(|(n, c)| format!("{n} {c:.2}")).collect();
        let _ = writeln!(md, "- {p} costs: {}", list.join(" < "));
    }
    let _ = writeln!(md);
    let mut header = "| Preference | Method | Total MAE |".to_string();
    for c in &top {
        let _ = write!(header, " {} MAE |", c.name);
    }
    let _ = writeln!(md, "{header}");
    let _ = writeln!(md, "|{}", "---|".repeat(3 + top.len()));
    let mut settings: Vec<&str> = set.q1_costs.iter().map(|(p, _)| p.as_str()).collect();
    if r.q1
        .iter()
        .any(|q| q.set == set.name && q.setting == RANDOM_SETTING)
    {
        settings.push(RANDOM_SETTING);
    }
    for p in settings {
        q1_setting_rows(md, r, set, p, &top, methods);
    }
    let _ = writeln!(md);
}

/// The rows of one Q1 setting `p` of `set`'s table: each method's total MAE and its MAE on
/// each class of `top`.
fn q1_setting_rows(
    md: &mut String,
    r: &EvalResults,
    set: &SetSummary,
    p: &str,
    top: &[&ClassShare],
    methods: &[MethodId],
) {
    let recs: Vec<_> =
        r.q1.iter()
            .filter(|q| q.set == set.name && q.setting == p)
            .collect();
    let totals: Vec<(MethodId, Option<f64>)> = methods
        .iter()
        .map(|&m| {
            let v: Vec<f64> = recs
                .iter()
                .filter(|q| q.method == m)
                .map(|q| q.total)
                .collect();
            (m, mean(&v))
        })
        .collect();
    let class_vals: Vec<Vec<(MethodId, Option<f64>)>> = top
        .iter()
        .map(|c| {
            methods
                .iter()
                .map(|&m| {
                    let mut sum = 0.0;
                    let mut n = 0u64;
                    for q in recs.iter().filter(|q| q.method == m) {
                        if let Some((_, v, k)) = q.per_class.iter().find(|(id, _, _)| *id == c.id) {
                            sum += v * *k as f64;
                            n += k;
                        }
                    }
                    (m, (n > 0).then(|| sum / n as f64))
                })
                .collect()
        })
        .collect();
    let best_total = best_of(&totals);
    let best_class: Vec<Option<f64>> = class_vals.iter().map(|v| best_of(v)).collect();
    for (i, &m) in methods.iter().enumerate() {
        let mut row = format!(
            "| {} | {} | {} |",
            if i == 0 { p } else { "" },
            m.label(),
            cell(totals[i].1, best_total.filter(|_| m != MethodId::Oracle), 4)
        );
        for (k, v) in class_vals.iter().enumerate() {
            let _ = write!(
                row,
                " {} |",
                cell(v[i].1, best_class[k].filter(|_| m != MethodId::Oracle), 4)
            );
        }
        let _ = writeln!(md, "{row}");
    }
}

/// Q2: the environments, then one table per path metric and the unreached deployments.
fn q2_section(md: &mut String, r: &EvalResults, methods: &[MethodId]) {
    let envs: Vec<String> = {
        let mut e: Vec<String> = r.q2.iter().map(|q| q.env.clone()).collect();
        e.sort();
        e.dedup();
        e
    };
    if envs.is_empty() {
        return;
    }
    let _ = writeln!(md, "## Q2: planned paths (lower is better)\n");
    let described: Vec<String> = r
        .sets
        .iter()
        .flat_map(|set| {
            set.environments.iter().map(move |e| {
                let n = set.images.iter().filter(|i| e.contains(i)).count();
                let which = if e.prefix.is_empty() {
                    String::new()
                } else {
                    format!(" `{}*`", e.prefix)
                };
                format!("{} {}{which} ({n} images)", e.name, set.name)
            })
        })
        .collect();
    let _ = writeln!(
        md,
        "Environments (each set's `preferences.json`, its first ordering): {}. Means over every \
         deployment (image x strength x start/goal pair); Hausdorff distance in planning-grid \
         cells. SPACER plans on the costmap it gives a planner (`spacer plan`'s). A method \
         that found no path is counted in `unreached` and left out of the mean.\n",
        described.join(", ")
    );
    let metric = |q: &Q2Record, k: usize| match k {
        0 => q.hausdorff_cells,
        1 => q.rho_star,
        _ => q.rho_hat,
    };
    for (k, title) in ["Hausdorff distance (cells)", "rho_star", "rho_hat"]
        .iter()
        .enumerate()
    {
        let _ = writeln!(md, "### {title}\n");
        let _ = writeln!(md, "| Method | {} |", envs.join(" | "));
        let _ = writeln!(md, "|---|{}", "---|".repeat(envs.len()));
        let table: Vec<Vec<(MethodId, Option<f64>)>> = envs
            .iter()
            .map(|e| {
                methods
                    .iter()
                    .map(|&m| {
                        let v: Vec<f64> =
                            r.q2.iter()
                                .filter(|q| &q.env == e && q.method == m)
                                .filter_map(|q| metric(q, k))
                                .collect();
                        (m, mean(&v))
                    })
                    .collect()
            })
            .collect();
        for (i, &m) in methods.iter().enumerate() {
            let mut row = format!("| {} |", m.label());
            for col in &table {
                let best = best_of(col).filter(|_| m != MethodId::Oracle);
                let _ = write!(row, " {} |", cell(col[i].1, best, 2));
            }
            let _ = writeln!(md, "{row}");
        }
        let _ = writeln!(md);
    }
    let unreached: Vec<String> = methods
        .iter()
        .filter_map(|&m| {
            let n =
                r.q2.iter()
                    .filter(|q| q.method == m && q.hausdorff_cells.is_none())
                    .count();
            (n > 0).then(|| format!("{}: {n}", m.label()))
        })
        .collect();
    let n_deploy = r.q2.iter().filter(|q| q.method == methods[0]).count();
    let _ = writeln!(
        md,
        "Deployments per method: {n_deploy}; unreached: {}.\n",
        if unreached.is_empty() {
            "none".to_string()
        } else {
            unreached.join(", ")
        }
    );
}

/// Every table cell where SPACER is not the best (oracle aside).
fn losses_section(md: &mut String, r: &EvalResults, methods: &[MethodId]) {
    let _ = writeln!(md, "## Where SPACER loses\n");
    let _ = writeln!(
        md,
        "Each line also gives SPACER's figure minus the other method's case by case, as a \
         mean with its standard error: image by image for Q1 (the same clicks and orderings), \
         deployment by deployment for Q2 (the same image, strength, start and goal, where \
         both reached the goal). A mean within about two standard errors of zero is within the \
         spread of the cases: one path that takes another corridor moves an environment's \
         Hausdorff mean by several cells.\n"
    );
    let losses = spacer_losses(r);
    if !methods.contains(&MethodId::Spacer) {
        let _ = writeln!(md, "SPACER was not evaluated (no checkpoint).\n");
    } else if losses.is_empty() {
        let _ = writeln!(
            md,
            "Nowhere: SPACER is best (oracle aside) in every table cell.\n"
        );
    } else {
        for l in losses {
            let _ = writeln!(md, "- {l}");
        }
        let _ = writeln!(md);
    }
}

/// Links to the figures.
fn figures_section(md: &mut String, r: &EvalResults) {
    if !r.figures.is_empty() {
        let _ = writeln!(md, "## Figures\n");
        for f in &r.figures {
            let _ = writeln!(md, "- [{f}]({f})");
        }
        let _ = writeln!(md);
    }
}

/// Every table cell where a non-oracle method beats SPACER.
pub(crate) fn spacer_losses(r: &EvalResults) -> Vec<String> {
    let mut out = Vec::new();
    // Q1 totals.
    let mut q1: BTreeMap<(String, String, MethodId), BTreeMap<Case, f64>> = BTreeMap::new();
    // An image has one case per fixed ordering and one per random ordering: the n-th of one
    // method pairs with the n-th of another.
    let mut seen: BTreeMap<(String, String, MethodId, String), usize> = BTreeMap::new();
    for q in &r.q1 {
        let count = seen
            .entry((q.set.clone(), q.setting.clone(), q.method, q.image.clone()))
            .or_insert(0);
        let key = Case {
            image: q.image.clone(),
            strength_bits: 0,
            pair: 0,
            repeat: *count,
        };
        *count += 1;
        if q.total.is_finite() {
            q1.entry((q.set.clone(), q.setting.clone(), q.method))
                .or_default()
                .insert(key, q.total);
        }
    }
    let mut keys: Vec<(String, String)> =
        q1.keys().map(|(s, p, _)| (s.clone(), p.clone())).collect();
    keys.dedup();
    for (set, p) in keys {
        let Some(spacer) = q1.get(&(set.clone(), p.clone(), MethodId::Spacer)) else {
            continue;
        };
        let Some(sp) = map_mean(spacer) else {
            continue;
        };
        for m in MethodId::ALL {
            if matches!(m, MethodId::Spacer | MethodId::Oracle) {
                continue;
            }
            let Some(other) = q1.get(&(set.clone(), p.clone(), m)) else {
                continue;
            };
            if let Some(v) = map_mean(other) {
                if v < sp {
                    let paired = paired_difference(spacer, other)
                        .map(|d| format!("; {}", d.describe("image by image", 4)))
                        .unwrap_or_default();
                    out.push(format!(
                        "Q1 {set} {p}: {} total MAE {v:.4} < SPACER {sp:.4}{paired}",
                        m.label()
                    ));
                }
            }
        }
    }
    // Q2.
    let mut q2: BTreeMap<(String, usize, MethodId), BTreeMap<Case, f64>> = BTreeMap::new();
    // Two sets may name an environment alike and hold images of one stem: the n-th such
    // deployment of one method pairs with the n-th of another, reached or not.
    let mut seen: BTreeMap<(String, MethodId, Case), usize> = BTreeMap::new();
    for q in &r.q2 {
        let first = Case::of(q);
        let count = seen
            .entry((q.env.clone(), q.method, first.clone()))
            .or_insert(0);
        let key = Case {
            repeat: *count,
            ..first
        };
        *count += 1;
        for (k, v) in [q.hausdorff_cells, q.rho_star, q.rho_hat]
            .iter()
            .enumerate()
        {
            if let Some(v) = v.filter(|v| v.is_finite()) {
                q2.entry((q.env.clone(), k, q.method))
                    .or_default()
                    .insert(key.clone(), v);
            }
        }
    }
    let names = ["Hausdorff", "rho_star", "rho_hat"];
    let mut keys: Vec<(String, usize)> = q2.keys().map(|(e, k, _)| (e.clone(), *k)).collect();
    keys.dedup();
    for (env, k) in keys {
        let Some(spacer) = q2.get(&(env.clone(), k, MethodId::Spacer)) else {
            continue;
        };
        let Some(sp) = map_mean(spacer) else {
            continue;
        };
        for m in MethodId::ALL {
            if matches!(m, MethodId::Spacer | MethodId::Oracle) {
                continue;
            }
            let Some(other) = q2.get(&(env.clone(), k, m)) else {
                continue;
            };
            if let Some(v) = map_mean(other) {
                if v < sp - 1e-9 {
                    let paired = paired_difference(spacer, other)
                        .map(|d| format!("; {}", d.describe("deployment by deployment", 2)))
                        .unwrap_or_default();
                    out.push(format!(
                        "Q2 {env} {}: {} {v:.2} < SPACER {sp:.2}{paired}",
                        names[k],
                        m.label()
                    ));
                }
            }
        }
    }
    out
}

/// One case that every method is scored on, so that two methods can be compared case by
/// case: a Q2 deployment (the image, the swept strength and the start/goal pair), or a Q1
/// costmap of an image under one setting (strength and pair 0).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Case {
    image: String,
    strength_bits: u32,
    pair: usize,
    /// How many cases of the same image, strength and pair came before this one.
    repeat: usize,
}

impl Case {
    /// The Q2 deployment of `q`.
    fn of(q: &Q2Record) -> Self {
        Case {
            image: q.image.clone(),
            strength_bits: q.strength.to_bits(),
            pair: q.pair,
            repeat: 0,
        }
    }
}

fn map_mean(values: &BTreeMap<Case, f64>) -> Option<f64> {
    let v: Vec<f64> = values.values().copied().collect();
    mean(&v)
}

/// SPACER's figure minus another method's, case by case.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PairedDifference {
    /// The mean difference.
    mean: f64,
    /// Its standard error, `sd / sqrt(n)` (`None` for a single case).
    std_error: Option<f64>,
    /// Cases where both have a figure.
    n: usize,
}

impl PairedDifference {
    /// `"SPACER minus it, {per}, +m ± se over n"`, with `digits` decimals.
    fn describe(&self, per: &str, digits: usize) -> String {
        let mut s = format!("SPACER minus it, {per}, {:+.digits$}", self.mean);
        if let Some(se) = self.std_error {
            let _ = write!(s, " ± {se:.digits$}");
        }
        let _ = write!(s, " over {}", self.n);
        s
    }
}

/// The mean of `a - b` over the cases both have, with its standard error.
fn paired_difference(a: &BTreeMap<Case, f64>, b: &BTreeMap<Case, f64>) -> Option<PairedDifference> {
    let d: Vec<f64> = a
        .iter()
        .filter_map(|(key, x)| b.get(key).map(|y| x - y))
        .collect();
    let n = d.len();
    let mean = mean(&d)?;
    let std_error = (n >= 2).then(|| {
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        (var / n as f64).sqrt()
    });
    Some(PairedDifference { mean, std_error, n })
}

/// The runtimes table and the lines under it.
fn runtimes_section(md: &mut String, r: &EvalResults, rt: &Runtimes) {
    let _ = writeln!(
        md,
        "## Runtimes (the machine that ran it, {} threads, working resolution; not deterministic)\n",
        rt.threads
    );
    let _ = writeln!(md, "| Method | seconds per image | images timed |");
    let _ = writeln!(md, "|---|---|---|");
    for m in &rt.methods {
        let _ = writeln!(md, "| {} | {:.3} | {} |", m.method.label(), m.mean_s, m.n);
    }
    let _ = writeln!(
        md,
        "\nFrozen encoder alone: {:.3} s per image (included above for nearest patch and \
         segmentation). 40-heading A*: {:.3} s per query ({} queries). Segmentation baseline \
         training: {:.1} s (0 when cached). Whole run: {:.0} s.\n",
        rt.encoder_mean_s, rt.planner_mean_s, rt.planner_n, rt.seg_training_s, rt.total_s
    );
    if let Some((loss, acc, kinds)) = &r.seg_baseline {
        let _ = writeln!(
            md,
            "Segmentation baseline: {} synthetic kinds, final training loss {loss:.3}, accuracy on \
             its training cells {:.1}%.\n",
            kinds.len(),
            100.0 * acc
        );
    }
}

/// The ablation tables.
fn q3_section(md: &mut String, r: &EvalResults) {
    let _ = writeln!(md, "## Q3: ablations\n");
    if !r.q3_context.is_empty() {
        let _ = writeln!(
            md,
            "### Context length (ordering P1, first images of every set; mean total MAE)\n"
        );
        let cm: Vec<MethodId> = MethodId::ALL
            .into_iter()
            .filter(|m| r.q3_context.iter().any(|q| q.method == *m))
            .collect();
        let mut lengths: Vec<String> = Vec::new();
        for q in &r.q3_context {
            if !lengths.contains(&q.length) {
                lengths.push(q.length.clone());
            }
        }
        let _ = writeln!(
            md,
            "| Context | mean pairs | {} |",
            cm.iter().map(|m| m.label()).collect::<Vec<_>>().join(" | ")
        );
        let _ = writeln!(md, "|---|---|{}", "---|".repeat(cm.len()));
        let cols: Vec<Vec<Option<f64>>> = cm
            .iter()
            .map(|&m| {
                lengths
                    .iter()
                    .map(|l| {
                        let v: Vec<f64> = r
                            .q3_context
                            .iter()
                            .filter(|q| &q.length == l && q.method == m)
                            .map(|q| q.total)
                            .collect();
                        mean(&v)
                    })
                    .collect()
            })
            .collect();
        for (li, l) in lengths.iter().enumerate() {
            let pairs: Vec<f64> = r
                .q3_context
                .iter()
                .filter(|q| &q.length == l && q.method == cm[0])
                .map(|q| q.n_pairs as f64)
                .collect();
            let mut row = format!("| {l} | {:.1} |", mean(&pairs).unwrap_or(0.0));
            for col in &cols {
                let best = col
                    .iter()
                    .flatten()
                    .fold(None, |a: Option<f64>, &x| Some(a.map_or(x, |a| a.min(x))));
                let _ = write!(row, " {} |", cell(col[li], best, 4));
            }
            let _ = writeln!(md, "{row}");
        }
        let _ = writeln!(md);
    }
    let _ = writeln!(
        md,
        "### Loss and head (Q1 orderings, first images of every set; mean total MAE)\n"
    );
    if r.q3_checkpoints.is_empty() {
        let _ = writeln!(md, "No checkpoint could be evaluated.\n");
    } else {
        let mut ckpts: Vec<(String, String, String)> = Vec::new();
        for q in &r.q3_checkpoints {
            let key = (q.checkpoint.clone(), q.loss.clone(), q.head.clone());
            if !ckpts.contains(&key) {
                ckpts.push(key);
            }
        }
        let set_names: Vec<String> = r.sets.iter().map(|s| s.name.clone()).collect();
        let _ = writeln!(
            md,
            "| Checkpoint | loss | head | {} | mean |",
            set_names.join(" | ")
        );
        let _ = writeln!(md, "|---|---|---|{}---|", "---|".repeat(set_names.len()));
        let value = |c: &str, set: Option<&str>| {
            let v: Vec<f64> = r
                .q3_checkpoints
                .iter()
                .filter(|q| q.checkpoint == c && set.is_none_or(|s| q.set == s))
                .map(|q| q.total)
                .collect();
            mean(&v)
        };
        let mut cols: Vec<Option<&str>> = set_names.iter().map(|s| Some(s.as_str())).collect();
        cols.push(None);
        let bests: Vec<Option<f64>> = cols
            .iter()
            .map(|s| {
                ckpts
                    .iter()
                    .filter_map(|(c, _, _)| value(c, *s))
                    .fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.min(x))))
            })
            .collect();
        for (c, l, h) in &ckpts {
            let mut row = format!("| {c} | {l} | {h} |");
            for (k, s) in cols.iter().enumerate() {
                let _ = write!(row, " {} |", cell(value(c, *s), bests[k], 4));
            }
            let _ = writeln!(md, "{row}");
        }
        let _ = writeln!(md);
    }
    for why in &r.missing_ablations {
        let _ = writeln!(md, "- Missing: {why}");
    }
    let _ = writeln!(md);
}

/// One line per set for the terminal: the mean Q1 total MAE of each method over the fixed
/// orderings and over the random orderings, each with its ratio to nearest patch (`x1.00` for
/// nearest patch itself; no ratio when nearest patch was not run).
pub fn q1_summary_lines(r: &EvalResults) -> Vec<String> {
    let methods = methods_present(r);
    let mut lines = Vec::new();
    for set in &r.sets {
        let part = |random: bool| -> Option<String> {
            let mean_of = |m: MethodId| {
                let v: Vec<f64> =
                    r.q1.iter()
                        .filter(|q| q.set == set.name && q.method == m)
                        .filter(|q| (q.setting == RANDOM_SETTING) == random)
                        .map(|q| q.total)
                        .collect();
                mean(&v)
            };
            let np = mean_of(MethodId::NearestPatch);
            let cells: Vec<String> = methods
                .iter()
                .filter_map(|&m| {
                    let v = mean_of(m)?;
                    Some(match np {
                        Some(np) if np > 0.0 => format!("{} {v:.4} (x{:.2})", m.short(), v / np),
                        _ => format!("{} {v:.4}", m.short()),
                    })
                })
                .collect();
            (!cells.is_empty()).then(|| cells.join(", "))
        };
        let fixed: Vec<&str> = set.q1_costs.iter().map(|(p, _)| p.as_str()).collect();
        let mut line = format!("q1 {} ({} images):", set.name, set.images.len());
        match part(false) {
            Some(p) => {
                let _ = write!(line, " fixed {}: {p};", fixed.join("/"));
            }
            None => line.push_str(" fixed: none;"),
        }
        match part(true) {
            Some(p) => {
                let _ = write!(line, " random {RANDOM_SETTING}: {p}");
            }
            None => line.push_str(" random: none"),
        }
        lines.push(line);
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::records::Q1Record;

    fn deployments(values: &[(&str, f32, usize, f64)]) -> BTreeMap<Case, f64> {
        values
            .iter()
            .map(|&(image, strength, pair, v)| {
                (
                    Case {
                        image: image.into(),
                        strength_bits: strength.to_bits(),
                        pair,
                        repeat: 0,
                    },
                    v,
                )
            })
            .collect()
    }

    #[test]
    fn paired_differences_match_deployments_and_give_the_standard_error() {
        let a = deployments(&[
            ("x", 0.1, 0, 5.0),
            ("x", 0.1, 1, 7.0),
            ("y", 0.5, 0, 2.0),
            ("y", 0.9, 0, 40.0),
        ]);
        // The last of `a` has no partner, and `b` has one that `a` lacks.
        let b = deployments(&[
            ("x", 0.1, 0, 4.0),
            ("x", 0.1, 1, 4.0),
            ("y", 0.5, 0, 4.0),
            ("z", 0.5, 0, 0.0),
        ]);
        let d = paired_difference(&a, &b).expect("three paired");
        // Differences 1, 3, -2: mean 2/3, sample variance 19/3, standard error sqrt(19/9).
        assert_eq!(d.n, 3);
        assert!((d.mean - 2.0 / 3.0).abs() < 1e-12, "{d:?}");
        let se = d.std_error.expect("three deployments");
        assert!((se - (19.0f64 / 9.0).sqrt()).abs() < 1e-12, "{d:?}");
        assert_eq!(
            d.describe("deployment by deployment", 2),
            "SPACER minus it, deployment by deployment, +0.67 ± 1.45 over 3"
        );
    }

    fn results(q1: Vec<Q1Record>, q2: Vec<Q2Record>) -> EvalResults {
        EvalResults {
            version: 1,
            seed: 0,
            quick: true,
            questions: vec![Question::Q1, Question::Q2],
            random_orderings: 2,
            beta: 5.0,
            checkpoint: None,
            anchor: None,
            max_side: 64,
            plan_max_side: 16,
            missing: vec![],
            missing_ablations: vec![],
            sets: vec![],
            q1,
            q2,
            q3_context: vec![],
            q3_checkpoints: vec![],
            seg_baseline: None,
            figures: vec![],
        }
    }

    #[test]
    fn q1_losses_pair_each_image_s_random_orderings_in_order() {
        let q1 = |method, total| Q1Record {
            set: "s".into(),
            setting: "R".into(),
            image: "a".into(),
            method,
            total,
            per_class: vec![],
            n_pairs: 1,
            random: None,
        };
        let records = vec![
            q1(MethodId::Spacer, 0.3),
            q1(MethodId::Spacer, 0.1),
            q1(MethodId::NearestColour, 0.1),
            q1(MethodId::NearestColour, 0.2),
        ];
        // Differences 0.2 and -0.1: mean 0.05, standard error 0.15.
        assert_eq!(
            spacer_losses(&results(records, vec![])),
            vec![
                "Q1 s R: Nearest colour (training-free) total MAE 0.1500 < SPACER 0.2000; \
                 SPACER minus it, image by image, +0.0500 ± 0.1500 over 2"
                    .to_string()
            ]
        );
    }

    fn record(method: MethodId, h: Option<f64>) -> Q2Record {
        Q2Record {
            env: "E1".into(),
            image: "a".into(),
            strength: 0.5,
            pair: 0,
            start: (0, 0),
            goal: (9, 9),
            method,
            hausdorff_cells: h,
            rho_star: h,
            rho_hat: h,
        }
    }

    #[test]
    fn repeated_deployments_pair_in_order_even_where_one_was_not_reached() {
        // Two sets that both name an environment E1 and hold an image `a`: SPACER did not
        // reach the goal of the first, so its one figure belongs with nearest colour's second.
        let q2 = vec![
            record(MethodId::Spacer, None),
            record(MethodId::NearestColour, Some(2.0)),
            record(MethodId::Spacer, Some(10.0)),
            record(MethodId::NearestColour, Some(5.0)),
        ];
        let losses = spacer_losses(&results(vec![], q2));
        assert!(
            losses.contains(
                &"Q2 E1 Hausdorff: Nearest colour (training-free) 3.50 < SPACER 10.00; \
                  SPACER minus it, deployment by deployment, +5.00 over 1"
                    .to_string()
            ),
            "{losses:#?}"
        );
    }

    #[test]
    fn one_paired_deployment_has_no_standard_error_and_none_has_no_difference() {
        let a = deployments(&[("x", 0.1, 0, 5.0)]);
        let b = deployments(&[("x", 0.1, 0, 8.0), ("x", 0.1, 1, 1.0)]);
        let d = paired_difference(&a, &b).expect("one paired");
        assert_eq!((d.n, d.mean, d.std_error), (1, -3.0, None));
        assert_eq!(
            d.describe("image by image", 4),
            "SPACER minus it, image by image, -3.0000 over 1"
        );
        assert_eq!(
            paired_difference(&a, &deployments(&[("y", 0.1, 0, 1.0)])),
            None
        );
    }
}
