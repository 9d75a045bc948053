//! Q1, the costmaps' accuracy: every method's MAE after min/max normalisation on the fixed
//! orderings of each set and on random orderings of each image; and the sets' summaries.

use spacer_model::normalize_min_max;

use super::shared::{rng_for, run_methods, Inputs, Prepared, Timer};
use crate::clicks::{ContextLength, SimulatedContext};
use crate::dataset::EvalSet;
use crate::error::Result;
use crate::legend::IGNORE_LABEL;
use crate::methods::MethodOutput;
use crate::metrics::{gt_costmap, mae_by_class};
use crate::question::Question;
use crate::records::{ClassShare, Q1Record, RandomOrdering, SetSummary};
use crate::settings::{random_settings, ClassCosts, PreferenceSetting};

/// Q1: the fixed orderings of each set, then the random orderings of each image. The sets'
/// summaries (with their orderings' costs) are made whether or not Q1 is asked for.
pub(super) fn run_q1(
    inputs: &Inputs<'_>,
    timer: &mut Timer,
) -> Result<(Vec<Q1Record>, Vec<SetSummary>)> {
    let cfg = inputs.cfg;
    let asks_q1 = cfg.questions.contains(&Question::Q1);
    let mut q1 = Vec::new();
    let mut summaries = Vec::new();
    for (set, prepared) in inputs.sets {
        let mut q1_costs = Vec::new();
        for ordering in set.preferences.ordering_list() {
            let setting = PreferenceSetting::q1(&ordering);
            let costs = setting.class_costs(&set.legend, &inputs.bt)?;
            q1_costs.push((
                setting.label.clone(),
                ordering
                    .classes
                    .iter()
                    .zip(&costs.unit)
                    .map(|(n, c)| (n.clone(), *c))
                    .collect(),
            ));
            if !asks_q1 {
                continue;
            }
            for p in prepared {
                q1.extend(q1_query(inputs, set, &setting, p, &costs, None, timer)?);
            }
            tracing::info!(set = %set.name, setting = %setting.label, "q1 done");
        }
        if asks_q1 && cfg.random_orderings > 0 {
            q1.extend(q1_random(inputs, set, prepared, timer)?);
            tracing::info!(set = %set.name, "q1 random orderings done");
        }
        summaries.push(set_summary(set, prepared, q1_costs));
    }
    Ok((q1, summaries))
}

/// Q1 on `cfg.random_orderings` random orderings of each image of `set`.
fn q1_random(
    inputs: &Inputs<'_>,
    set: &EvalSet,
    prepared: &[Prepared],
    timer: &mut Timer,
) -> Result<Vec<Q1Record>> {
    let cfg = inputs.cfg;
    let mut q1 = Vec::new();
    for p in prepared {
        let draw_label = format!("q1-random/{}/{}", set.name, p.image.stem);
        let draws = random_settings(
            &p.image.labels,
            &set.legend,
            cfg.random_orderings,
            &mut rng_for(cfg.seed, &draw_label),
        );
        for (k, setting) in draws.iter().enumerate() {
            let costs = setting.class_costs(&set.legend, &inputs.bt)?;
            let random = RandomOrdering {
                draw: k,
                classes: setting.ordering.classes.clone(),
                strengths: setting.strengths.clone(),
            };
            q1.extend(q1_query(
                inputs,
                set,
                setting,
                p,
                &costs,
                Some(random),
                timer,
            )?);
        }
    }
    Ok(q1)
}

/// The Q1 records of one query, `setting` on image `p`: the methods run on an operator
/// simulated with the query's own seed (from the set, the ordering's name and the image), and
/// each costmap normalised and scored. None when the image has too few clickable classes.
fn q1_query(
    inputs: &Inputs<'_>,
    set: &EvalSet,
    setting: &PreferenceSetting,
    p: &Prepared,
    costs: &ClassCosts,
    random: Option<RandomOrdering>,
    timer: &mut Timer,
) -> Result<Vec<Q1Record>> {
    let label = format!("q1/{}/{}/{}", set.name, setting.ordering.name, p.image.stem);
    let Some((sim, outs)) = run_methods(
        inputs.methods,
        p,
        costs,
        ContextLength::Chain,
        &mut rng_for(inputs.cfg.seed, &label),
        inputs.available,
        timer,
    )?
    else {
        return Ok(Vec::new());
    };
    Ok(q1_records(set, setting, p, costs, &sim, outs, random))
}

/// The Q1 records of one query: each method's costmap normalised and scored.
fn q1_records(
    set: &EvalSet,
    setting: &PreferenceSetting,
    p: &Prepared,
    costs: &ClassCosts,
    sim: &SimulatedContext,
    outs: Vec<MethodOutput>,
    random: Option<RandomOrdering>,
) -> Vec<Q1Record> {
    let gt = gt_costmap(&p.image.labels, &costs.lut());
    outs.into_iter()
        .map(|o| {
            let norm = normalize_min_max(&o.costs, &gt);
            let m = mae_by_class(&norm, &gt, &p.image.labels);
            Q1Record {
                set: set.name.clone(),
                setting: setting.label.clone(),
                image: p.image.stem.clone(),
                method: o.method,
                total: m.total,
                per_class: m.per_class,
                n_pairs: sim.pairs.len(),
                random: random.clone(),
            }
        })
        .collect()
}

fn set_summary(
    set: &EvalSet,
    prepared: &[Prepared],
    q1_costs: Vec<(String, Vec<(String, f32)>)>,
) -> SetSummary {
    let mut counts = [0u64; 256];
    for p in prepared {
        for l in p.image.labels.pixels() {
            if l.0[0] != IGNORE_LABEL {
                counts[l.0[0] as usize] += 1;
            }
        }
    }
    let total: u64 = counts.iter().sum::<u64>().max(1);
    let mut classes: Vec<ClassShare> = set
        .legend
        .classes
        .iter()
        .filter(|c| counts[c.id as usize] > 0)
        .map(|c| ClassShare {
            id: c.id,
            name: c.name.clone(),
            fraction: counts[c.id as usize] as f64 / total as f64,
        })
        .collect();
    classes.sort_by(|a, b| b.fraction.total_cmp(&a.fraction).then(a.id.cmp(&b.id)));
    SetSummary {
        name: set.name.clone(),
        images: prepared.iter().map(|p| p.image.stem.clone()).collect(),
        sizes: prepared
            .iter()
            .map(|p| p.image.image.dimensions())
            .collect(),
        classes,
        q1_costs,
        environments: set.preferences.environments.clone(),
    }
}
