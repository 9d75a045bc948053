//! The evaluation run: loads the sets and the methods, runs Q1, Q2 and Q3, and writes
//! `results.json`, `runtimes.json`, `RESULTS.md` and the figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use spacer_model::Spacer;
use spacer_nn::{TaesdVariant, TinyAutoencoder, VaeWeights};
use spacer_prefs::BradleyTerry;

use crate::clicks::{simulate_operator, ClickConfig, ClickSites, ContextLength, SimulatedContext};
use crate::dataset::{discover_sets, load_set, resolve_eval_dir, EvalImage, EvalSet, LoadConfig};
use crate::error::{Error, Result};
use crate::figures;
use crate::legend::IGNORE_LABEL;
use crate::methods::{encode_for_methods, MethodId, MethodOutput, MethodSet, Query};
use crate::metrics::{gt_costmap, mae_by_class};
use crate::planning::{
    evaluate_method, plan_ground_truth, planning_grid, sample_endpoints, PlanSetup,
};
use crate::preferences::{Environment, SetPreferences};
use crate::question::Question;
use crate::raster::{downsample_mean, fill_nearest};
use crate::records::{
    ClassShare, EvalResults, MethodRuntime, Q1Record, Q2Record, Q3CheckpointRecord,
    Q3ContextRecord, RandomOrdering, Runtimes, SetSummary, RESULTS_VERSION,
};
use crate::report;
use crate::segmentation::{write_atomic, SegConfig, SegmentationBaseline};
use crate::settings::{
    random_settings, ClassCosts, PreferenceSetting, FIGURE_SWEEP_STRENGTHS, Q2_SWEEP_STRENGTHS,
};
use spacer_model::normalize_min_max;

/// Where a run writes when no output directory is given: the committed `docs/results` only for
/// the full run (every question and method on the default sets, not `--quick`);
/// `target/eval-quick` for a quick run; `target/eval-partial` for any other run (some questions
/// or methods, or one's own sets), so that no smoke or selection run overwrites tracked files.
pub fn default_out_dir(workspace_root: &Path, cfg: &EvalConfig) -> PathBuf {
    if cfg.quick {
        return workspace_root.join("target/eval-quick");
    }
    let same_dir = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    let full = cfg.questions == Question::ALL
        && cfg.methods.is_none()
        && same_dir(&cfg.eval_dir, &resolve_eval_dir(None, workspace_root));
    if full {
        workspace_root.join("docs/results")
    } else {
        workspace_root.join("target/eval-partial")
    }
}

/// Everything a run needs.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Directory holding the evaluation sets.
    pub eval_dir: PathBuf,
    /// The paper network's checkpoint directory (`None` or absent: its rows are reported
    /// missing).
    pub checkpoint: Option<PathBuf>,
    /// The context-anchored checkpoint directory (`None` or absent: SPACER's rows are reported
    /// missing).
    pub anchor: Option<PathBuf>,
    /// Directory searched for the Q3 loss/head ablation checkpoints (every subdirectory with a
    /// `config.json`).
    pub checkpoints_root: Option<PathBuf>,
    /// Frozen autoencoder weights (flag; then `SPACER_VAE_DIR`, cache, download).
    pub vae: Option<PathBuf>,
    /// The synthetic training set the segmentation baseline learns from.
    pub synth_data: PathBuf,
    /// Where the trained segmentation baseline is cached.
    pub cache_dir: PathBuf,
    /// Output directory ([`default_out_dir`] unless one is given).
    pub out_dir: PathBuf,
    /// The questions to answer (default: all).
    pub questions: Vec<Question>,
    /// The methods to run (`None`: every available one). The segmentation baseline is trained
    /// only when one of its variants is asked for.
    pub methods: Option<Vec<MethodId>>,
    /// Random orderings per image in Q1 (0: none).
    pub random_orderings: usize,
    /// Seed of every random choice.
    pub seed: u64,
    /// A handful of images, small resolution: a smoke test in under two minutes.
    pub quick: bool,
    /// Working resolution (longest side, pixels).
    pub max_side: u32,
    /// Images per set (`None`: all).
    pub images_per_set: Option<usize>,
    /// Images per set for the Q3 ablations.
    pub q3_images_per_set: usize,
    /// The simulated operator.
    pub click: ClickConfig,
    /// Q2 deployments.
    pub plan: PlanSetup,
    /// The Q2 strengths of the swept pair.
    pub q2_strengths: Vec<f32>,
    /// The segmentation baseline's training.
    pub seg: SegConfig,
    /// Settings of the "SPACER + context refinement" method.
    pub refine: spacer_model::RefineConfig,
    /// Command-line flags beyond `--seed`/`--quick` that reproduce this run (as the user typed
    /// them, e.g. `["--checkpoints-root", "data/runs/ablations"]`); printed in the report.
    pub extra_flags: Vec<String>,
}

impl EvalConfig {
    /// The full run's settings (see `docs/EVAL.md`).
    pub fn full(workspace_root: &Path, eval_dir: PathBuf, seed: u64) -> Self {
        EvalConfig {
            eval_dir,
            checkpoint: Some(workspace_root.join("data/checkpoints/spacer-default")),
            anchor: Some(workspace_root.join("data/checkpoints/spacer-anchored")),
            checkpoints_root: Some(workspace_root.join("data/checkpoints")),
            vae: None,
            synth_data: workspace_root.join("data/runs/synth-train"),
            cache_dir: workspace_root.join("target/spacer-eval-cache"),
            out_dir: workspace_root.join("docs/results"),
            questions: Question::ALL.to_vec(),
            methods: None,
            random_orderings: 2,
            seed,
            quick: false,
            max_side: 192,
            images_per_set: None,
            q3_images_per_set: 4,
            click: ClickConfig::default(),
            plan: PlanSetup::default(),
            q2_strengths: Q2_SWEEP_STRENGTHS.to_vec(),
            seg: SegConfig {
                seed,
                ..SegConfig::default()
            },
            refine: spacer_model::RefineConfig::default(),
            extra_flags: Vec::new(),
        }
    }

    /// The `--quick` settings: one image per environment of a set (one for a set without
    /// environments), 128 px, one deployment per image and two strengths; written under
    /// `target/eval-quick`.
    pub fn quick(workspace_root: &Path, eval_dir: PathBuf, seed: u64) -> Self {
        let mut cfg = Self::full(workspace_root, eval_dir, seed);
        cfg.quick = true;
        cfg.out_dir = default_out_dir(workspace_root, &cfg);
        cfg.max_side = 128;
        cfg.images_per_set = Some(4);
        cfg.q3_images_per_set = 1;
        cfg.plan.max_side = 64;
        cfg.plan.pairs_per_image = 1;
        cfg.q2_strengths = vec![Q2_SWEEP_STRENGTHS[0], Q2_SWEEP_STRENGTHS[2]];
        cfg.click.patch_px = 24;
        cfg.seg = SegConfig::quick(seed);
        cfg
    }
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The raw numbers.
    pub results: EvalResults,
    /// The timings.
    pub runtimes: Runtimes,
    /// The files written.
    pub files: Vec<PathBuf>,
}

/// A seed derived from the run seed and a label (FNV-1a), so every random choice has its own
/// stream and adding one does not shift the others.
pub(crate) fn derive_seed(seed: u64, label: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in label.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

pub(crate) fn rng_for(seed: u64, label: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive_seed(seed, label))
}

/// An image with what every experiment reuses.
struct Prepared {
    image: EvalImage,
    latents: Tensor,
    sites: ClickSites,
}

/// Timings collected along the run.
#[derive(Default)]
struct Timer {
    method: BTreeMap<MethodId, (f64, usize)>,
    encoder: (f64, usize),
    planner: (f64, usize),
}

impl Timer {
    fn add_outputs(&mut self, outs: &[MethodOutput]) {
        for o in outs {
            let e = self.method.entry(o.method).or_insert((0.0, 0));
            e.0 += o.seconds;
            e.1 += 1;
        }
    }
}

/// Kept for the figures.
struct QualitativeCase {
    env: String,
    image: RgbImage,
    size: (u32, u32),
    gt: Vec<f32>,
    maps: Vec<(MethodId, Vec<f32>)>,
    plan_size: (usize, usize),
    start: (usize, usize),
    goal: (usize, usize),
    gt_path: Vec<(usize, usize)>,
    paths: Vec<(MethodId, Vec<(usize, usize)>)>,
}

/// The frozen autoencoder and the methods' models, loaded once per run.
struct Models {
    weights: VaeWeights,
    vae: TinyAutoencoder,
    spacer: Option<Spacer>,
    seg: Option<SegmentationBaseline>,
    anchor: Option<spacer_model::AnchorNet>,
    /// The checkpoint's model of strengths (or the synthetic data's).
    bt: BradleyTerry,
    /// The checkpoint directory's name, when the paper's network loaded.
    checkpoint_name: Option<String>,
    /// The methods asked for that cannot run, and why.
    missing: Vec<(MethodId, String)>,
    /// Seconds spent loading or training the segmentation baseline.
    seg_training_s: f64,
}

/// What every question reads: the run's settings, the methods and the prepared sets.
struct Inputs<'a> {
    cfg: &'a EvalConfig,
    methods: &'a MethodSet<'a>,
    /// The methods asked for that can run.
    available: &'a [MethodId],
    sets: &'a [(EvalSet, Vec<Prepared>)],
    bt: BradleyTerry,
}

/// Runs the whole evaluation and writes its outputs into `cfg.out_dir`.
pub fn run_eval(cfg: &EvalConfig) -> Result<EvalOutcome> {
    let t_run = Instant::now();
    let asks = |q: Question| cfg.questions.contains(&q);
    let requested: Vec<MethodId> = cfg
        .methods
        .clone()
        .unwrap_or_else(|| MethodId::ALL.to_vec());
    let models = load_models(cfg, &requested)?;
    let methods = MethodSet {
        vae: &models.vae,
        spacer: models.spacer.as_ref(),
        anchor: models.anchor.as_ref(),
        seg: models.seg.as_ref(),
        bt: models.bt,
        refine: cfg.refine,
    };
    let available: Vec<MethodId> = methods
        .available()
        .into_iter()
        .filter(|m| requested.contains(m))
        .collect();
    let mut timer = Timer::default();
    let sets = load_sets(cfg, &models.vae, &mut timer)?;
    let inputs = Inputs {
        cfg,
        methods: &methods,
        available: &available,
        sets: &sets,
        bt: models.bt,
    };

    let (q1, summaries) = run_q1(&inputs, &mut timer)?;
    let (q2, cases) = run_q2(&inputs, &mut timer)?;
    let q3_context = run_q3_context(&inputs, &mut timer)?;
    // Q3: loss and head checkpoints (when SPACER is asked for).
    let (q3_checkpoints, missing_ablations) =
        if asks(Question::Q3) && requested.contains(&MethodId::SpacerPaper) {
            checkpoint_ablations(cfg, &models.weights, &models.vae, &models.bt, &sets)?
        } else {
            (Vec::new(), Vec::new())
        };
    if asks(Question::Runtimes) && timer.method.is_empty() {
        run_runtimes_alone(&inputs, &mut timer)?;
    }
    let figure_files = write_figures(&inputs, &cases)?;

    let mut results = EvalResults {
        version: RESULTS_VERSION,
        seed: cfg.seed,
        quick: cfg.quick,
        questions: cfg.questions.clone(),
        random_orderings: cfg.random_orderings,
        beta: models.bt.beta,
        checkpoint: models.checkpoint_name.clone(),
        anchor: models.anchor.as_ref().and_then(|_| {
            cfg.anchor
                .as_ref()
                .and_then(|p| p.file_name())
                .map(|n| n.to_string_lossy().to_string())
        }),
        max_side: cfg.max_side,
        plan_max_side: cfg.plan.max_side,
        missing: models.missing.clone(),
        missing_ablations,
        sets: summaries,
        q1,
        q2,
        q3_context,
        q3_checkpoints,
        seg_baseline: models.seg.as_ref().map(|s| {
            let (l, a) = s.training_summary();
            (l, a, s.kinds().to_vec())
        }),
        figures: Vec::new(),
    };
    results.figures = figure_files
        .iter()
        .filter_map(|f| f.strip_prefix(&cfg.out_dir).ok())
        .map(|p| p.display().to_string())
        .collect();
    let runtimes = runtimes_of(&timer, models.seg_training_s, t_run);
    let files = write_outputs(cfg, &results, &runtimes, figure_files)?;
    Ok(EvalOutcome {
        results,
        runtimes,
        files,
    })
}

/// Loads the frozen autoencoder, the paper's network (whose beta sets the ground truth), the
/// segmentation baseline (when one of its variants is asked for by a question that runs
/// methods) and the context-anchored network.
fn load_models(cfg: &EvalConfig, requested: &[MethodId]) -> Result<Models> {
    let asks = |q: Question| cfg.questions.contains(&q);
    let device = Device::Cpu;
    let weights = VaeWeights::resolve(cfg.vae.as_deref())
        .map_err(|e| Error::Config(format!("frozen autoencoder: {e}")))?;
    let vae = TinyAutoencoder::load(&weights, TaesdVariant::Taef2, &device)
        .map_err(|e| Error::Config(format!("frozen autoencoder: {e}")))?;
    let mut missing: Vec<(MethodId, String)> = Vec::new();
    // Loaded even when no SPACER method is asked for: its beta sets the ground truth, so that
    // every run on a checkpoint measures against the same costs.
    let (spacer, spacer_missing) = load_spacer(cfg.checkpoint.as_deref(), &weights);
    if let Some(reason) = spacer_missing {
        for m in requested.iter().filter(|m| m.needs_spacer()) {
            missing.push((*m, reason.clone()));
        }
    }
    let checkpoint_name = spacer.as_ref().and_then(|_| {
        cfg.checkpoint
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().to_string())
    });
    let beta = match &spacer {
        Some(s) => s.config().beta,
        None => synth_beta(&cfg.synth_data),
    };
    let bt = BradleyTerry::new(beta).map_err(|e| Error::Config(e.to_string()))?;

    let t_seg = Instant::now();
    let seg_wanted = requested.iter().any(|m| m.needs_segmentation())
        && [Question::Q1, Question::Q2, Question::Runtimes]
            .into_iter()
            .any(asks);
    let seg = match seg_wanted.then(|| load_seg(&vae, cfg)) {
        None => None,
        Some(Ok(s)) => Some(s),
        Some(Err(e)) => {
            tracing::warn!("segmentation baseline unavailable: {e}");
            for m in requested.iter().filter(|m| m.needs_segmentation()) {
                missing.push((*m, e.to_string()));
            }
            None
        }
    };
    let seg_training_s = t_seg.elapsed().as_secs_f64();
    let anchor = load_anchor(cfg.anchor.as_deref());
    Ok(Models {
        weights,
        vae,
        spacer,
        seg,
        anchor,
        bt,
        checkpoint_name,
        missing,
        seg_training_s,
    })
}

/// Loads every set of `cfg.eval_dir` (every subfolder with images/, labels/ and legend.tsv)
/// and prepares its images: their latents and their click sites.
fn load_sets(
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

/// Q1: the fixed orderings of each set, then the random orderings of each image. The sets'
/// summaries (with their orderings' costs) are made whether or not Q1 is asked for.
fn run_q1(inputs: &Inputs<'_>, timer: &mut Timer) -> Result<(Vec<Q1Record>, Vec<SetSummary>)> {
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
                let label = format!("q1/{}/{}/{}", set.name, setting.label, p.image.stem);
                let Some((sim, outs)) = run_methods(
                    inputs.methods,
                    p,
                    &costs,
                    ContextLength::Chain,
                    &mut rng_for(cfg.seed, &label),
                    inputs.available,
                    timer,
                )?
                else {
                    continue;
                };
                q1.extend(q1_records(set, &setting, p, &costs, &sim, outs, None));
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
            let label = format!("q1/{}/{}/{}", set.name, setting.ordering.name, p.image.stem);
            let Some((sim, outs)) = run_methods(
                inputs.methods,
                p,
                &costs,
                ContextLength::Chain,
                &mut rng_for(cfg.seed, &label),
                inputs.available,
                timer,
            )?
            else {
                continue;
            };
            let random = RandomOrdering {
                draw: k,
                classes: setting.ordering.classes.clone(),
                strengths: setting.strengths.clone(),
            };
            q1.extend(q1_records(
                set,
                setting,
                p,
                &costs,
                &sim,
                outs,
                Some(random),
            ));
        }
    }
    Ok(q1)
}

/// One Q2 query: an environment's image under one strength of the swept pair.
struct Q2Query<'b> {
    env: &'b Environment,
    /// The setting's label, part of the image's seed label.
    setting_label: &'b str,
    strength: f32,
    costs: &'b ClassCosts,
    /// Whether the query's first deployment is kept for the figures.
    keep_case: bool,
}

/// Q2: the planned paths of every method in every environment, over the swept strengths;
/// also the deployments the figures show (the first of each environment at the middle
/// strength).
fn run_q2(inputs: &Inputs<'_>, timer: &mut Timer) -> Result<(Vec<Q2Record>, Vec<QualitativeCase>)> {
    let cfg = inputs.cfg;
    let asks_q2 = cfg.questions.contains(&Question::Q2);
    let mut q2 = Vec::new();
    let mut cases: Vec<QualitativeCase> = Vec::new();
    let planner_cfg = cfg.plan.planner_config();
    let mut planner =
        spacer_plan::Planner::new(&planner_cfg).map_err(|e| Error::Plan(e.to_string()))?;
    let q2_envs: Vec<_> = inputs
        .sets
        .iter()
        .filter(|_| asks_q2)
        .flat_map(|(set, prepared)| {
            set.preferences
                .environments
                .iter()
                .map(move |env| (set, prepared, env))
        })
        .collect();
    for (set, prepared, env) in q2_envs {
        let ordering = set.preferences.primary_ordering();
        let images: Vec<&Prepared> = prepared
            .iter()
            .filter(|p| env.contains(&p.image.stem))
            .collect();
        for (si, &strength) in cfg.q2_strengths.iter().enumerate() {
            let setting = PreferenceSetting::sweep(&ordering, strength);
            let costs = setting.class_costs(&set.legend, &inputs.bt)?;
            for (ii, p) in images.iter().enumerate() {
                let query = Q2Query {
                    env,
                    setting_label: &setting.label,
                    strength,
                    costs: &costs,
                    keep_case: ii == 0 && si == cfg.q2_strengths.len() / 2,
                };
                let (records, case) = q2_image(inputs, &mut planner, &query, p, timer)?;
                q2.extend(records);
                cases.extend(case);
            }
        }
        tracing::info!(env = %env.name, "q2 done");
    }
    Ok((q2, cases))
}

/// Q2 on one image: the methods' costmaps, then for each sampled start and goal the ground
/// truth's path and each method's path scored against it.
fn q2_image(
    inputs: &Inputs<'_>,
    planner: &mut spacer_plan::Planner,
    query: &Q2Query<'_>,
    p: &Prepared,
    timer: &mut Timer,
) -> Result<(Vec<Q2Record>, Option<QualitativeCase>)> {
    let cfg = inputs.cfg;
    let env = query.env;
    let mut q2 = Vec::new();
    let mut case = None;
    let label = format!("q2/{}/{}/{}", env.name, query.setting_label, p.image.stem);
    let mut rng = rng_for(cfg.seed, &label);
    let Some((_, outs)) = run_methods(
        inputs.methods,
        p,
        query.costs,
        ContextLength::Chain,
        &mut rng,
        inputs.available,
        timer,
    )?
    else {
        return Ok((q2, case));
    };
    let (w, h) = p.image.image.dimensions();
    let (w, h) = (w as usize, h as usize);
    let gt = gt_costmap(&p.image.labels, &query.costs.lut());
    let gt_filled = fill_nearest(&gt, w, h, 0.5);
    let (pw, ph) = cfg.plan.grid_size(w, h);
    let gt_grid = planning_grid(&gt_filled, w, h, pw, ph)?;
    let labelled: Vec<f32> = gt
        .iter()
        .map(|g| f32::from(u8::from(g.is_finite())))
        .collect();
    let valid: Vec<bool> = downsample_mean(&labelled, w, h, pw, ph)
        .iter()
        .map(|f| *f >= 0.99)
        .collect();
    let min_dist = cfg.plan.min_dist_frac * ((pw * pw + ph * ph) as f64).sqrt();
    let endpoints = sample_endpoints(&valid, pw, ph, cfg.plan.pairs_per_image, min_dist, &mut rng);
    let grids: Vec<(MethodId, spacer_plan::CostGrid, Vec<f32>)> = outs
        .iter()
        .map(|o| {
            let norm = normalize_min_max(&o.costs, &gt);
            planning_grid(&norm, w, h, pw, ph).map(|g| (o.method, g, norm))
        })
        .collect::<Result<_>>()?;
    for (pi, &(start, goal)) in endpoints.iter().enumerate() {
        let Some((gt_path, secs)) = plan_ground_truth(planner, &gt_grid, start, goal)? else {
            continue;
        };
        timer.planner.0 += secs;
        timer.planner.1 += 1;
        let mut paths = Vec::new();
        for (m, grid, _) in &grids {
            let r = evaluate_method(
                planner,
                &gt_grid,
                &gt_path,
                grid,
                start,
                goal,
                cfg.plan.cost_per_cell,
            )?;
            if let Some(r) = &r {
                timer.planner.0 += r.plan_seconds;
                timer.planner.1 += 1;
                paths.push((*m, r.path.clone()));
            }
            q2.push(Q2Record {
                env: env.name.clone(),
                image: p.image.stem.clone(),
                strength: query.strength,
                pair: pi,
                start,
                goal,
                method: *m,
                hausdorff_cells: r.as_ref().map(|r| r.hausdorff_cells),
                rho_star: r.as_ref().map(|r| r.rho_star),
                rho_hat: r.as_ref().map(|r| r.rho_hat),
            });
        }
        if query.keep_case && pi == 0 {
            case = Some(QualitativeCase {
                env: env.name.clone(),
                image: p.image.image.clone(),
                size: (w as u32, h as u32),
                gt: gt.clone(),
                maps: grids.iter().map(|(m, _, n)| (*m, n.clone())).collect(),
                plan_size: (pw, ph),
                start,
                goal,
                gt_path: gt_path.clone(),
                paths,
            });
        }
    }
    Ok((q2, case))
}

/// Q3's context-length ablation: the MAE of the context-driven methods over the first
/// `cfg.q3_images_per_set` images of each set, for each context length.
fn run_q3_context(inputs: &Inputs<'_>, timer: &mut Timer) -> Result<Vec<Q3ContextRecord>> {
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

/// Runtimes alone: one timed query per image and method (the first ordering's Q1 setting, its
/// own seeds, nothing recorded), for a run in which no other question timed any.
fn run_runtimes_alone(inputs: &Inputs<'_>, timer: &mut Timer) -> Result<()> {
    for (set, prepared) in inputs.sets {
        let setting = PreferenceSetting::q1(&set.preferences.primary_ordering());
        let costs = setting.class_costs(&set.legend, &inputs.bt)?;
        for p in prepared {
            let label = format!("runtimes/{}/{}", set.name, p.image.stem);
            run_methods(
                inputs.methods,
                p,
                &costs,
                ContextLength::Chain,
                &mut rng_for(inputs.cfg.seed, &label),
                inputs.available,
                timer,
            )?;
        }
    }
    Ok(())
}

/// The figures (with Q2, whose deployments they show): the strength sweep, the qualitative
/// comparison and each kept deployment's paths.
fn write_figures(inputs: &Inputs<'_>, cases: &[QualitativeCase]) -> Result<Vec<PathBuf>> {
    let cfg = inputs.cfg;
    let fig_dir = cfg.out_dir.join("figures");
    let mut figure_files = Vec::new();
    if cfg.questions.contains(&Question::Q2) {
        if let Some(f) =
            strength_sweep_figure(cfg, inputs.methods, inputs.sets, &inputs.bt, &fig_dir)?
        {
            figure_files.push(f);
        }
    }
    if !cases.is_empty() {
        figure_files.push(qualitative_figure(cases, inputs.available, &fig_dir)?);
        for c in cases {
            figure_files.push(paths_figure(c, &fig_dir)?);
        }
    }
    Ok(figure_files)
}

/// The run's timings: each method's mean query time (the shared encoder's added to the
/// methods that use its latents), the encoder's, the planner's and the whole run's.
fn runtimes_of(timer: &Timer, seg_training_s: f64, t_run: Instant) -> Runtimes {
    let threads = candle_core::utils::get_num_threads();
    let mean = |(s, n): (f64, usize)| if n > 0 { s / n as f64 } else { 0.0 };
    let encoder_mean_s = mean(timer.encoder);
    Runtimes {
        methods: timer
            .method
            .iter()
            .map(|(&m, &(s, n))| {
                let extra = match m {
                    MethodId::NearestPatch | MethodId::SegWeighted | MethodId::SegArgmax => {
                        encoder_mean_s
                    }
                    _ => 0.0,
                };
                MethodRuntime {
                    method: m,
                    mean_s: mean((s, n)) + extra,
                    n,
                }
            })
            .collect(),
        encoder_mean_s,
        planner_mean_s: mean(timer.planner),
        planner_n: timer.planner.1,
        seg_training_s,
        total_s: t_run.elapsed().as_secs_f64(),
        threads,
    }
}

/// Writes `results.json`, `runtimes.json` (when asked for) and `RESULTS.md`; returns every file
/// of the run, the figures first.
fn write_outputs(
    cfg: &EvalConfig,
    results: &EvalResults,
    runtimes: &Runtimes,
    figure_files: Vec<PathBuf>,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(&cfg.out_dir).map_err(|e| Error::io(&cfg.out_dir, e))?;
    let mut files = figure_files;
    let json = |v: &dyn erased::Json, name: &str| -> Result<PathBuf> {
        let path = cfg.out_dir.join(name);
        let text = v.to_json().map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        write_atomic(&path, text.as_bytes())?;
        Ok(path)
    };
    files.push(json(results, "results.json")?);
    let timed = cfg
        .questions
        .contains(&Question::Runtimes)
        .then_some(runtimes);
    if timed.is_some() {
        files.push(json(runtimes, "runtimes.json")?);
    }
    let md = report::render_markdown(results, timed, &cfg_summary(cfg));
    let md_path = cfg.out_dir.join("RESULTS.md");
    write_atomic(&md_path, md.as_bytes())?;
    files.push(md_path);
    Ok(files)
}

mod erased {
    /// Pretty JSON of either record type.
    pub(super) trait Json {
        fn to_json(&self) -> serde_json::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn to_json(&self) -> serde_json::Result<String> {
            serde_json::to_string_pretty(self).map(|mut s| {
                s.push('\n');
                s
            })
        }
    }
}

/// A line describing the run's settings for the report.
fn cfg_summary(cfg: &EvalConfig) -> report::RunSettings {
    report::RunSettings {
        command: {
            let mut c = if cfg.quick {
                format!("cargo xtask eval --quick --seed {}", cfg.seed)
            } else {
                format!("cargo xtask eval --seed {}", cfg.seed)
            };
            for f in &cfg.extra_flags {
                c.push(' ');
                c.push_str(f);
            }
            c
        },
        max_side: cfg.max_side,
        plan_max_side: cfg.plan.max_side,
        n_headings: cfg.plan.n_headings,
        cost_per_cell: cfg.plan.cost_per_cell,
        pairs_per_image: cfg.plan.pairs_per_image,
        q2_strengths: cfg.q2_strengths.clone(),
        patch_px: cfg.click.patch_px,
    }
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

fn run_methods(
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

/// The context-anchored checkpoint, if it loads (a warning says why not).
fn load_anchor(dir: Option<&Path>) -> Option<spacer_model::AnchorNet> {
    let dir = dir?;
    match spacer_model::AnchorNet::load(dir) {
        Ok(net) => Some(net),
        Err(e) => {
            tracing::warn!("no context-anchored checkpoint: {e}");
            None
        }
    }
}

/// The SPACER checkpoint, or why there is none.
fn load_spacer(
    checkpoint: Option<&Path>,
    weights: &VaeWeights,
) -> (Option<Spacer>, Option<String>) {
    let reason = match checkpoint {
        None => "no checkpoint given".to_string(),
        Some(dir) if !dir.join("config.json").is_file() => {
            format!("no checkpoint at {} (config.json missing)", dir.display())
        }
        Some(dir) => match Spacer::load(dir, weights) {
            Ok(s) => return (Some(s), None),
            Err(e) => format!("checkpoint {} cannot be loaded: {e}", dir.display()),
        },
    };
    tracing::warn!("no SPACER checkpoint: {reason}");
    (None, Some(reason))
}

/// How many Q2 environments a set's `preferences.json` defines (read ahead of the set, to
/// size a quick run).
fn environment_count(set_dir: &Path) -> Result<usize> {
    let legend_path = set_dir.join("legend.tsv");
    let text = std::fs::read_to_string(&legend_path).map_err(|e| Error::io(&legend_path, e))?;
    let legend = crate::legend::Legend::parse(&text, &legend_path)?;
    Ok(SetPreferences::read(set_dir, &legend)?.environments.len())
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

/// The Bradley-Terry scale of the synthetic data (its manifest, else the generator's default).
fn synth_beta(dir: &Path) -> f32 {
    spacer_synth::read_manifest(dir)
        .map(|m| m.config.beta)
        .unwrap_or_else(|_| spacer_synth::SynthConfig::default().beta)
}

fn load_seg(vae: &TinyAutoencoder, cfg: &EvalConfig) -> Result<SegmentationBaseline> {
    let manifest = spacer_synth::read_manifest(&cfg.synth_data).map_err(|e| {
        Error::Config(format!(
            "no synthetic training set at {}: {e}",
            cfg.synth_data.display()
        ))
    })?;
    let key = format!(
        "seg-{:016x}",
        derive_seed(
            cfg.seg.seed,
            &format!(
                "{}/{}/{}/{}/{}/{}/{}",
                manifest.seed,
                manifest.count,
                cfg.seg.max_scenes,
                cfg.seg.steps,
                cfg.seg.batch,
                cfg.seg.hidden,
                cfg.seg.lr
            )
        )
    );
    SegmentationBaseline::load_or_train(vae, &cfg.synth_data, &cfg.cache_dir.join(key), &cfg.seg)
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

/// Q3 loss and head ablations: every checkpoint under `checkpoints_root` (the default one
/// included as the reference), Q1 orderings on the first images of each set.
fn checkpoint_ablations(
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

/// Rows: orderings P1..P3; columns: strengths of the first pair. SPACER, or nearest patch when
/// no checkpoint exists.
fn strength_sweep_figure(
    cfg: &EvalConfig,
    methods: &MethodSet<'_>,
    sets: &[(EvalSet, Vec<Prepared>)],
    bt: &BradleyTerry,
    dir: &Path,
) -> Result<Option<PathBuf>> {
    let pick = sets
        .iter()
        .find(|(s, p)| s.name == "aerial-potsdam" && !p.is_empty())
        .or_else(|| sets.iter().find(|(_, p)| !p.is_empty()));
    let Some((set, prepared)) = pick else {
        return Ok(None);
    };
    let orderings = set.preferences.ordering_list();
    let p = &prepared[0];
    let method = if methods.anchor.is_some() {
        MethodId::Spacer
    } else {
        MethodId::NearestPatch
    };
    let mut rows = Vec::new();
    let mut row_labels = Vec::new();
    let mut timer = Timer::default();
    for ordering in &orderings {
        let mut row = vec![p.image.image.clone()];
        for &s in &FIGURE_SWEEP_STRENGTHS {
            let setting = PreferenceSetting::sweep(ordering, s);
            let costs = setting.class_costs(&set.legend, bt)?;
            // The same seed for every strength: the same clicks, only the strength changes.
            let label = format!("sweep/{}/{}/{}", set.name, ordering.name, p.image.stem);
            let outs = run_methods(
                methods,
                p,
                &costs,
                ContextLength::Chain,
                &mut rng_for(cfg.seed, &label),
                &[method],
                &mut timer,
            )?;
            let (w, h) = p.image.image.dimensions();
            let tile = match outs.and_then(|(_, o)| o.into_iter().next()) {
                Some(o) => {
                    let min = o.costs.iter().cloned().fold(f32::INFINITY, f32::min);
                    let max = o.costs.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let r = (max - min).max(1e-9);
                    let unit: Vec<f32> = o.costs.iter().map(|c| (c - min) / r).collect();
                    figures::costmap_image(&unit, w, h)
                }
                None => RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128])),
            };
            row.push(tile);
        }
        let first_two = ordering
            .classes
            .iter()
            .take(2)
            .cloned()
            .collect::<Vec<_>>()
            .join(" < ");
        row_labels.push(format!("{} {}", ordering.name, first_two));
        rows.push(row);
    }
    let mut col_labels = vec!["IMAGE".to_string()];
    col_labels.extend(FIGURE_SWEEP_STRENGTHS.iter().map(|s| format!("S={s:.2}")));
    let (w, h) = p.image.image.dimensions();
    let grid = figures::Grid {
        rows,
        row_labels,
        col_labels,
        tile_w: 192,
        tile_h: (192 * h / w).max(32),
        caption: format!(
            "{} {}: strength of the first pair swept, others {:.2}; {}",
            set.name,
            p.image.stem,
            crate::settings::SWEEP_BASE_STRENGTH,
            method.short()
        ),
    };
    let path = dir.join("strength_sweep.png");
    figures::save_png_atomic(&grid.render(), &path)?;
    Ok(Some(path))
}

fn path_points(path: &[(usize, usize)], plan: (usize, usize), size: (u32, u32)) -> Vec<(f32, f32)> {
    let sx = size.0 as f32 / plan.0 as f32;
    let sy = size.1 as f32 / plan.1 as f32;
    path.iter()
        .map(|&(x, y)| ((x as f32 + 0.5) * sx, (y as f32 + 0.5) * sy))
        .collect()
}

const WHITE: image::Rgb<u8> = image::Rgb([255, 255, 255]);
const RED: image::Rgb<u8> = image::Rgb([230, 30, 30]);

fn method_color(m: MethodId) -> image::Rgb<u8> {
    match m {
        MethodId::Oracle => image::Rgb([160, 160, 160]),
        MethodId::Spacer => image::Rgb([230, 30, 30]),
        MethodId::SpacerPaper => image::Rgb([150, 60, 200]),
        MethodId::SpacerRefined => image::Rgb([120, 0, 40]),
        MethodId::OrderingOnly => image::Rgb([255, 140, 0]),
        MethodId::NearestPatch => image::Rgb([30, 144, 255]),
        MethodId::NearestColour => image::Rgb([120, 200, 60]),
        MethodId::SegWeighted => image::Rgb([200, 0, 200]),
        MethodId::SegArgmax => image::Rgb([0, 200, 200]),
    }
}

/// Rows: environments; columns: image, ground truth, each method; white = ground-truth path,
/// red = the method's path.
fn qualitative_figure(
    cases: &[QualitativeCase],
    available: &[MethodId],
    dir: &Path,
) -> Result<PathBuf> {
    let mut rows = Vec::new();
    let mut row_labels = Vec::new();
    for c in cases {
        let (w, h) = c.size;
        let gt_pts = path_points(&c.gt_path, c.plan_size, c.size);
        let s = path_points(&[c.start, c.goal], c.plan_size, c.size);
        let mut row = Vec::new();
        let mut img = c.image.clone();
        figures::draw_path(&mut img, &gt_pts, 2.0, WHITE);
        figures::draw_endpoints(&mut img, s[0], s[1], 3.0);
        row.push(img);
        let mut gt = figures::costmap_image(&c.gt, w, h);
        figures::draw_path(&mut gt, &gt_pts, 2.0, WHITE);
        figures::draw_endpoints(&mut gt, s[0], s[1], 3.0);
        row.push(gt);
        for m in available {
            let mut tile = match c.maps.iter().find(|(mm, _)| mm == m) {
                Some((_, map)) => figures::costmap_image(map, w, h),
                None => RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128])),
            };
            figures::draw_path(&mut tile, &gt_pts, 2.0, WHITE);
            if let Some((_, p)) = c.paths.iter().find(|(mm, _)| mm == m) {
                figures::draw_path(&mut tile, &path_points(p, c.plan_size, c.size), 2.0, RED);
            }
            figures::draw_endpoints(&mut tile, s[0], s[1], 3.0);
            row.push(tile);
        }
        row_labels.push(c.env.clone());
        rows.push(row);
    }
    let mut col_labels = vec!["IMAGE".to_string(), "GROUND TRUTH".to_string()];
    col_labels.extend(available.iter().map(|m| m.short().to_uppercase()));
    let grid = figures::Grid {
        rows,
        row_labels,
        col_labels,
        tile_w: 160,
        tile_h: 160,
        caption: "white: path on the ground truth; red: path on the method's costmap".into(),
    };
    let path = dir.join("qualitative.png");
    figures::save_png_atomic(&grid.render(), &path)?;
    Ok(path)
}

/// One environment's image with the ground-truth path and every method's path, and a legend.
fn paths_figure(c: &QualitativeCase, dir: &Path) -> Result<PathBuf> {
    let scale = 2u32;
    let (w, h) = c.size;
    let mut img = image::imageops::resize(
        &c.image,
        w * scale,
        h * scale,
        image::imageops::FilterType::Nearest,
    );
    let big = (w * scale, h * scale);
    for (m, p) in &c.paths {
        figures::draw_path(
            &mut img,
            &path_points(p, c.plan_size, big),
            3.0,
            method_color(*m),
        );
    }
    figures::draw_path(
        &mut img,
        &path_points(&c.gt_path, c.plan_size, big),
        3.0,
        WHITE,
    );
    let s = path_points(&[c.start, c.goal], c.plan_size, big);
    figures::draw_endpoints(&mut img, s[0], s[1], 5.0);
    let legend_h = 14 * (c.paths.len() as u32 + 1) + 8;
    let mut out = RgbImage::from_pixel(
        big.0.max(360),
        big.1 + legend_h,
        image::Rgb([255, 255, 255]),
    );
    image::imageops::replace(&mut out, &img, 0, 0);
    let mut y = big.1 + 4;
    figures::draw_text(
        &mut out,
        4,
        y,
        &format!("{} GROUND TRUTH (WHITE)", c.env),
        1,
        image::Rgb([0, 0, 0]),
    );
    for (m, _) in &c.paths {
        y += 14;
        figures::draw_disc(&mut out, 10.0, y as f32 + 3.5, 4.0, method_color(*m));
        figures::draw_text(&mut out, 20, y, m.short(), 1, image::Rgb([0, 0, 0]));
    }
    let path = dir.join(format!("paths_{}.png", c.env));
    figures::save_png_atomic(&out, &path)?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_full_run_writes_the_committed_results_by_default() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let committed = root.join("docs/results");
        let sets = resolve_eval_dir(None, &root);
        // A quick run, as the integration test and `cargo xtask eval --quick` build it.
        let quick = EvalConfig::quick(&root, sets.clone(), 0);
        assert_eq!(quick.out_dir, root.join("target/eval-quick"));
        assert_eq!(default_out_dir(&root, &quick), quick.out_dir);
        assert!(!quick.out_dir.starts_with(&committed));
        // The full run writes docs/results; a selection or one's own sets do not.
        let full = EvalConfig::full(&root, sets.clone(), 0);
        assert_eq!(default_out_dir(&root, &full), committed);
        let mut q1_only = full.clone();
        q1_only.questions = vec![Question::Q1];
        let mut some_methods = full.clone();
        some_methods.methods = Some(vec![MethodId::NearestPatch]);
        let own = EvalConfig::full(&root, root.join("../shared/val"), 0);
        for cfg in [q1_only, some_methods, own] {
            let out = default_out_dir(&root, &cfg);
            assert_eq!(out, root.join("target/eval-partial"));
            assert!(!out.starts_with(&committed));
        }
    }

    #[test]
    fn questions_parse_in_run_order() {
        assert_eq!(
            Question::parse_list("runtimes,q1").expect("list"),
            vec![Question::Q1, Question::Runtimes]
        );
        let e = Question::parse_list("q1,q4").expect_err("unknown");
        assert!(e.to_string().contains("`q4`"));
        assert!(Question::parse_list("").is_err());
    }
}
