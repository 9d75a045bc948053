//! What every question of the run shares: the seeds of its random choices, the prepared
//! images (latents and click sites), the timings, and one query of the methods.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use spacer_nn::TinyAutoencoder;
use spacer_prefs::BradleyTerry;

use super::config::EvalConfig;
use crate::clicks::{simulate_operator, ClickSites, ContextLength, SimulatedContext};
use crate::dataset::{discover_sets, load_set, EvalImage, EvalSet, LoadConfig};
use crate::error::{Error, Result};
use crate::methods::{encode_for_methods, MethodId, MethodOutput, MethodSet, Query};
use crate::preferences::SetPreferences;
use crate::settings::ClassCosts;

/// A seed derived from the run seed and a label (FNV-1a), so every random choice has its own
/// stream and adding one does not shift the others.
pub(super) fn derive_seed(seed: u64, label: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in label.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The random stream of the choice named `label` (see [`derive_seed`]).
pub(super) fn rng_for(seed: u64, label: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive_seed(seed, label))
}

/// An image with what every experiment reuses.
pub(super) struct Prepared {
    pub(super) image: EvalImage,
    pub(super) latents: Tensor,
    pub(super) sites: ClickSites,
}

/// Timings collected along the run.
#[derive(Default)]
pub(super) struct Timer {
    pub(super) method: BTreeMap<MethodId, (f64, usize)>,
    pub(super) encoder: (f64, usize),
    pub(super) planner: (f64, usize),
}

impl Timer {
    pub(super) fn add_outputs(&mut self, outs: &[MethodOutput]) {
        for o in outs {
            let e = self.method.entry(o.method).or_insert((0.0, 0));
            e.0 += o.seconds;
            e.1 += 1;
        }
    }
}

/// What every question reads: the run's settings, the methods and the prepared sets.
pub(super) struct Inputs<'a> {
    pub(super) cfg: &'a EvalConfig,
    pub(super) methods: &'a MethodSet<'a>,
    /// The same methods as a planner is given them: SPACER's costmaps at its planning
    /// sharpness ([`spacer_model::AnchorNet::for_planning`]). Q2 plans on these.
    pub(super) planning: &'a MethodSet<'a>,
    /// The methods asked for that can run.
    pub(super) available: &'a [MethodId],
    pub(super) sets: &'a [(EvalSet, Vec<Prepared>)],
    pub(super) bt: BradleyTerry,
}

/// Loads every set of `cfg.eval_dir` (every subfolder with images/, labels/ and legend.tsv)
/// and prepares its images: their latents and their click sites.
pub(super) fn load_sets(
    cfg: &EvalConfig,
    vae: &TinyAutoencoder,
    timer: &mut Timer,
) -> Result<Vec<(EvalSet, Vec<Prepared>)>> {
    let mut sets: Vec<(EvalSet, Vec<Prepared>)> = Vec::new();
    for name in discover_sets(&cfg.eval_dir)? {
        // Quick: one image per environment (spread over them), one for a set without any.
        let limit = if cfg.quick {
            let per_env = environment_count(&cfg.eval_dir.join(&name))?.max(1);
            Some(cfg.images_per_set.map_or(per_env, |n| n.min(per_env)))
        } else {
            cfg.images_per_set
        };
        let set = load_set(
            &cfg.eval_dir,
            &name,
            &LoadConfig {
                max_side: cfg.max_side,
                limit,
            },
        )?;
        for env in &set.preferences.environments {
            if let Some((other, _)) = sets.iter().find(|(s, _)| {
                s.preferences
                    .environments
                    .iter()
                    .any(|e| e.name == env.name)
            }) {
                return Err(Error::Config(format!(
                    "environment `{}` is defined by both {} and {}: give each a name of its own \
                     in preferences.json",
                    env.name, other.name, set.name
                )));
            }
        }
        let class_ids: Vec<u8> = set.legend.classes.iter().map(|c| c.id).collect();
        let mut prepared = Vec::with_capacity(set.images.len());
        for image in &set.images {
            let t0 = Instant::now();
            let latents = encode_for_methods(vae, &image.image)?;
            timer.encoder.0 += t0.elapsed().as_secs_f64();
            timer.encoder.1 += 1;
            let sites = ClickSites::find(&image.labels, &class_ids, &cfg.click);
            prepared.push(Prepared {
                image: image.clone(),
                latents,
                sites,
            });
        }
        tracing::info!(set = %name, images = prepared.len(), "loaded");
        sets.push((set, prepared));
    }
    Ok(sets)
}

pub(super) fn run_methods(
    methods: &MethodSet<'_>,
    p: &Prepared,
    costs: &ClassCosts,
    length: ContextLength,
    rng: &mut ChaCha8Rng,
    which: &[MethodId],
    timer: &mut Timer,
) -> Result<Option<(SimulatedContext, Vec<MethodOutput>)>> {
    let Some(sim) = simulate_operator(&p.sites, costs, length, &methods.bt, rng) else {
        tracing::debug!(image = %p.image.stem, "fewer than two clickable classes; skipped");
        return Ok(None);
    };
    let outs = methods.run(
        &Query {
            image: &p.image,
            latents: &p.latents,
            context: &sim,
            costs,
        },
        which,
    )?;
    timer.add_outputs(&outs);
    Ok(Some((sim, outs)))
}

/// How many Q2 environments a set's `preferences.json` defines (read ahead of the set, to
/// size a quick run).
fn environment_count(set_dir: &Path) -> Result<usize> {
    let legend_path = set_dir.join("legend.tsv");
    let text = std::fs::read_to_string(&legend_path).map_err(|e| Error::io(&legend_path, e))?;
    let legend = crate::legend::Legend::parse(&text, &legend_path)?;
    Ok(SetPreferences::read(set_dir, &legend)?.environments.len())
}
