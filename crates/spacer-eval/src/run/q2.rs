//! Q2, planning: in every environment, over the swept strengths, each method's path against
//! the ground truth's (Hausdorff distance and regrets), and the deployments the figures show.

use image::RgbImage;
use spacer_model::normalize_min_max;

use super::shared::{rng_for, run_methods, Inputs, Prepared, Timer};
use crate::clicks::ContextLength;
use crate::error::Result;
use crate::methods::MethodId;
use crate::metrics::gt_costmap;
use crate::planning::{evaluate_method, plan_ground_truth, planning_grid, sample_endpoints};
use crate::preferences::Environment;
use crate::question::Question;
use crate::raster::{downsample_mean, fill_nearest};
use crate::records::Q2Record;
use crate::settings::{ClassCosts, PreferenceSetting};

/// Kept for the figures.
pub(super) struct QualitativeCase {
    pub(super) env: String,
    pub(super) image: RgbImage,
    pub(super) size: (u32, u32),
    pub(super) gt: Vec<f32>,
    pub(super) maps: Vec<(MethodId, Vec<f32>)>,
    pub(super) plan_size: (usize, usize),
    pub(super) start: (usize, usize),
    pub(super) goal: (usize, usize),
    pub(super) gt_path: Vec<(usize, usize)>,
    pub(super) paths: Vec<(MethodId, Vec<(usize, usize)>)>,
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
pub(super) fn run_q2(
    inputs: &Inputs<'_>,
    timer: &mut Timer,
) -> Result<(Vec<Q2Record>, Vec<QualitativeCase>)> {
    let cfg = inputs.cfg;
    let asks_q2 = cfg.questions.contains(&Question::Q2);
    let mut q2 = Vec::new();
    let mut cases: Vec<QualitativeCase> = Vec::new();
    let planner_cfg = cfg.plan.planner_config();
    let mut planner = spacer_plan::Planner::new(&planner_cfg)?;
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
        inputs.planning,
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
