//! Q3, the ablations: the context's length, and the loss and head of the paper's network
//! (every checkpoint under the checkpoints' folder).

use spacer_model::{normalize_min_max, Spacer};
use spacer_nn::{TinyAutoencoder, VaeWeights};
use spacer_prefs::BradleyTerry;

use super::config::EvalConfig;
use super::shared::{rng_for, run_methods, Inputs, Prepared, Timer};
use crate::clicks::ContextLength;
use crate::dataset::EvalSet;
use crate::error::Result;
use crate::methods::{MethodId, MethodSet};
use crate::metrics::{gt_costmap, mae_by_class};
use crate::question::Question;
use crate::records::{Q3CheckpointRecord, Q3ContextRecord};
use crate::settings::PreferenceSetting;

/// Q3's context-length ablation: the MAE of the context-driven methods over the first
/// `cfg.q3_images_per_set` images of each set, for each context length.
pub(super) fn run_q3_context(
    inputs: &Inputs<'_>,
    timer: &mut Timer,
) -> Result<Vec<Q3ContextRecord>> {
    let cfg = inputs.cfg;
    let mut q3_context = Vec::new();
    let context_methods: Vec<MethodId> = [
        MethodId::Spacer,
        MethodId::SpacerPaper,
        MethodId::SpacerRefined,
        MethodId::NearestPatch,
    ]
    .into_iter()
    .filter(|m| inputs.available.contains(m))
    .collect();
    let asks_q3 = cfg.questions.contains(&Question::Q3);
    for (set, prepared) in inputs.sets.iter().filter(|_| asks_q3) {
        let setting = PreferenceSetting::q1(&set.preferences.primary_ordering());
        let costs = setting.class_costs(&set.legend, &inputs.bt)?;
        for p in prepared.iter().take(cfg.q3_images_per_set) {
            let gt = gt_costmap(&p.image.labels, &costs.lut());
            for (label, length) in context_lengths() {
                let seed_label = format!("q3/{}/{}/{label}", set.name, p.image.stem);
                let Some((sim, outs)) = run_methods(
                    inputs.methods,
                    p,
                    &costs,
                    length,
                    &mut rng_for(cfg.seed, &seed_label),
                    &context_methods,
                    timer,
                )?
                else {
                    continue;
                };
                for o in outs {
                    let norm = normalize_min_max(&o.costs, &gt);
                    q3_context.push(Q3ContextRecord {
                        set: set.name.clone(),
                        image: p.image.stem.clone(),
                        length: label.to_string(),
                        n_pairs: sim.pairs.len(),
                        method: o.method,
                        total: mae_by_class(&norm, &gt, &p.image.labels).total,
                    });
                }
            }
        }
    }
    Ok(q3_context)
}

/// The context lengths of the Q3 ablation.
fn context_lengths() -> Vec<(&'static str, ContextLength)> {
    vec![
        ("1 pair", ContextLength::Pairs(1)),
        ("2 pairs", ContextLength::Pairs(2)),
        ("chain (n-1 pairs)", ContextLength::Chain),
        ("8 pairs", ContextLength::Pairs(8)),
        ("16 pairs", ContextLength::Pairs(16)),
    ]
}

/// Q3 loss and head ablations: every checkpoint under `checkpoints_root` (the default one
/// included as the reference), Q1 orderings on the first images of each set.
pub(super) fn checkpoint_ablations(
    cfg: &EvalConfig,
    weights: &VaeWeights,
    vae: &TinyAutoencoder,
    bt: &BradleyTerry,
    sets: &[(EvalSet, Vec<Prepared>)],
) -> Result<(Vec<Q3CheckpointRecord>, Vec<String>)> {
    let mut records = Vec::new();
    let mut found: Vec<(String, String)> = Vec::new();
    let mut dirs = Vec::new();
    if let Some(root) = &cfg.checkpoints_root {
        if let Ok(entries) = std::fs::read_dir(root) {
            for e in entries.flatten() {
                if e.path().join("config.json").is_file() {
                    dirs.push(e.path());
                }
            }
        }
    }
    dirs.sort();
    for dir in dirs {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let spacer = match Spacer::load(&dir, weights) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(checkpoint = %name, "ablation checkpoint skipped: {e}");
                continue;
            }
        };
        let loss = serde_json::to_value(spacer.config().train.loss)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| format!("{:?}", spacer.config().train.loss));
        let head = serde_json::to_value(spacer.config().model.head)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_else(|| format!("{:?}", spacer.config().model.head));
        found.push((loss.clone(), head.clone()));
        let methods = MethodSet {
            vae,
            spacer: Some(&spacer),
            anchor: None,
            seg: None,
            bt: *bt,
            refine: cfg.refine,
        };
        let mut timer = Timer::default();
        for (set, prepared) in sets {
            for ordering in set.preferences.ordering_list() {
                let setting = PreferenceSetting::q1(&ordering);
                let costs = setting.class_costs(&set.legend, bt)?;
                for p in prepared.iter().take(cfg.q3_images_per_set) {
                    let label = format!("q1/{}/{}/{}", set.name, setting.label, p.image.stem);
                    let Some((_, outs)) = run_methods(
                        &methods,
                        p,
                        &costs,
                        ContextLength::Chain,
                        &mut rng_for(cfg.seed, &label),
                        &[MethodId::SpacerPaper],
                        &mut timer,
                    )?
                    else {
                        continue;
                    };
                    let gt = gt_costmap(&p.image.labels, &costs.lut());
                    for o in outs {
                        let norm = normalize_min_max(&o.costs, &gt);
                        records.push(Q3CheckpointRecord {
                            checkpoint: name.clone(),
                            loss: loss.clone(),
                            head: head.clone(),
                            set: set.name.clone(),
                            setting: setting.label.clone(),
                            image: p.image.stem.clone(),
                            total: mae_by_class(&norm, &gt, &p.image.labels).total,
                        });
                    }
                }
            }
        }
    }
    let mut missing = Vec::new();
    for (loss, head, what) in [
        (
            "both",
            "decoder",
            "L1 + L2 with the VAE decoder (the paper's model)",
        ),
        ("l1_only", "decoder", "L1 only"),
        ("l2_only", "decoder", "L2 only"),
        ("both", "light", "decoder-free light head"),
    ] {
        if !found.iter().any(|(l, h)| l == loss && h == head) {
            missing.push(format!(
                "{what}: no checkpoint with loss `{loss}` and head `{head}` under {}",
                cfg.checkpoints_root
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| "(none given)".into())
            ));
        }
    }
    Ok((records, missing))
}
