//! What the server keeps (images, costmaps, elicitations) and the work of its jobs: costmaps
//! with their per-pair report, plans, and the candidates of an elicitation round. Queued jobs
//! hold their inputs weakly, so a store's budget really bounds memory, and a job whose inputs
//! were evicted before it ran is cancelled.

use std::sync::{Arc, Mutex, OnceLock, Weak};

use image::RgbImage;
use serde_json::{json, Value};
use spacer_prefs::{BradleyTerry, Patch, PreferenceContext};

use super::http::{HttpError, HttpResult};
use super::jobs::{JobError, Refused, Work};
use super::store::Weigh;
use super::{lock, App};
use crate::elicit::Elicitation;
use crate::engine::{cell_to_pixel, pixel_to_cell, PlannedPath, PreparedImage, Progress};
use crate::render::{colorize, png_bytes_rgb, png_bytes_rgba, render_overlay, OverlayConfig};
use crate::Result;
use spacer_model::Costmap;

pub(super) struct StoredImage {
    pub(super) image: RgbImage,
    pub(super) name: String,
    /// The costmap method's image-only work, made by the first costmap of the image and
    /// dropped with it.
    pub(super) prepared: OnceLock<PreparedImage>,
}

impl Weigh for StoredImage {
    fn bytes(&self) -> usize {
        self.image.as_raw().len() + self.prepared.get().map_or(0, PreparedImage::bytes)
    }
}

/// The method's image-only work on a stored image: kept from an earlier costmap, or made now.
/// Work made now is kept with the image and counted in the image store's budget when the two
/// fit that budget together; otherwise it serves this job only (a store that kept it would
/// hold more than its budget).
fn prepared_work(
    app: &App,
    image_id: u64,
    stored: &StoredImage,
    progress: &Progress,
) -> Result<PreparedImage> {
    if let Some(prepared) = stored.prepared.get() {
        return Ok(prepared.clone());
    }
    let made = app.engine.method.prepare(&stored.image, progress)?;
    let budget = app.cfg.limits.images.max_bytes;
    if stored.image.as_raw().len().saturating_add(made.bytes()) > budget {
        tracing::info!(
            "image {image_id}: its prepared work ({} bytes) does not fit the image budget; not kept",
            made.bytes()
        );
        return Ok(made);
    }
    let prepared = stored.prepared.get_or_init(|| made).clone();
    lock(&app.images).reweigh(image_id);
    Ok(prepared)
}

pub(super) struct StoredCostmap {
    pub(super) raster: Costmap,
    /// The costmap a planner is given, where it differs from `raster`
    /// ([`crate::CostmapMethod::planning_costmap`]).
    pub(super) planning: Option<Costmap>,
    pub(super) image_id: u64,
    pub(super) png: Vec<u8>,
}

impl Weigh for StoredCostmap {
    fn bytes(&self) -> usize {
        std::mem::size_of_val(self.raster.costs())
            + self
                .planning
                .as_ref()
                .map_or(0, |c| std::mem::size_of_val(c.costs()))
            + self.png.len()
    }
}

impl StoredCostmap {
    /// The costmap paths are planned on.
    pub(super) fn for_planning(&self) -> &Costmap {
        self.planning.as_ref().unwrap_or(&self.raster)
    }
}

pub(super) struct ElicitSession {
    pub(super) elicitation: Elicitation,
    pub(super) image_id: u64,
    pub(super) start_px: (u32, u32),
    pub(super) goal_px: (u32, u32),
    /// Overlay PNG of each candidate of the current round.
    pub(super) candidate_pngs: Vec<Vec<u8>>,
}

impl Weigh for ElicitSession {
    fn bytes(&self) -> usize {
        self.candidate_pngs.iter().map(Vec::len).sum::<usize>() + 4096
    }
}

/// Queues `work` as a new job of `kind`; a full queue is 503 with `Retry-After`.
pub(super) fn submit(app: &App, kind: &'static str, work: Work) -> HttpResult<u64> {
    let id = app.new_id();
    match app.jobs.submit(id, kind, work) {
        Ok(()) => Ok(id),
        Err(Refused::Full { depth }) => Err(HttpError::busy(
            format!("{depth} jobs are already waiting; try again in a few seconds"),
            5,
        )),
        Err(Refused::Closed) => Err(HttpError::new(503, "the server is shutting down")),
    }
}

fn gone(what: &str) -> JobError {
    JobError::Cancelled(format!(
        "its {what} was dropped from the server's memory (too many newer ones); load it again"
    ))
}

/// Per pair: the costmap's mean cost in each rectangle and the strength those means give
/// under `bt`, the Bradley-Terry model of the method that made the costmap, so the operator
/// sees how well the costmap follows the context on its own scale.
pub(super) fn pair_report(
    raster: &Costmap,
    image_size: (u32, u32),
    context: &PreferenceContext,
    bt: &BradleyTerry,
) -> Vec<Value> {
    let mean = |p: &Patch| -> Option<f32> {
        let Patch::Rect {
            x,
            y,
            width,
            height,
        } = p
        else {
            return None;
        };
        let (x0, y0) = pixel_to_cell((*x, *y), image_size, raster);
        let (x1, y1) = pixel_to_cell(
            (
                x.saturating_add(*width).saturating_sub(1),
                y.saturating_add(*height).saturating_sub(1),
            ),
            image_size,
            raster,
        );
        raster.rect_mean(x0, y0, x1 - x0 + 1, y1 - y0 + 1)
    };
    context
        .iter()
        .map(|pair| match (mean(&pair.preferred), mean(&pair.other)) {
            (Some(a), Some(b)) => json!({
                "preferred_mean": a, "other_mean": b,
                "achieved_strength": bt.strength_from_mask_means(a, b),
                "requested_strength": pair.strength,
            }),
            _ => json!({ "requested_strength": pair.strength }),
        })
        .collect()
}

/// The costmap of a stored image from its prepared work ([`prepared_work`]), stored, with its
/// summary.
fn compute_costmap(
    app: &App,
    image_id: u64,
    stored: &StoredImage,
    prepared: &PreparedImage,
    context: &PreferenceContext,
    progress: &Progress,
) -> Result<(u64, Arc<StoredCostmap>, Value)> {
    let method = &app.engine.method;
    let (raster, planning) =
        method.costmaps_prepared(&stored.image, prepared, context, progress)?;
    let png = png_bytes_rgba(&colorize(&raster))?;
    let (lo, hi) = raster.finite_range().unwrap_or((f32::NAN, f32::NAN));
    let pairs = pair_report(
        &raster,
        stored.image.dimensions(),
        context,
        &method.bradley_terry(),
    );
    let warnings =
        spacer_model::context_warnings(context).map_err(|source| crate::Error::Model {
            method: method.name(),
            source: Box::new(source),
        })?;
    let id = app.new_id();
    let summary = json!({
        "costmap_id": id,
        "width": raster.width(),
        "height": raster.height(),
        "min_cost": lo,
        "max_cost": hi,
        "method": method.name(),
        "url": format!("/api/costmaps/{id}.png"),
        "pairs": pairs,
        "warnings": warnings,
        "image_name": stored.name,
    });
    let costmap = Arc::new(StoredCostmap {
        raster,
        planning,
        image_id,
        png,
    });
    lock(&app.costmaps).insert(id, costmap.clone());
    Ok((id, costmap, summary))
}

/// Queues a costmap job for image `image_id` (held weakly until the job runs).
pub(super) fn spawn_costmap_job(
    app: &Arc<App>,
    image_id: u64,
    stored: &Arc<StoredImage>,
    context: PreferenceContext,
) -> HttpResult<Value> {
    let weak_app = Arc::downgrade(app);
    let image = Arc::downgrade(stored);
    let job_id = submit(
        app,
        "costmap",
        Box::new(move |progress| {
            let (Some(app), Some(stored)) = (weak_app.upgrade(), image.upgrade()) else {
                return Err(gone("image"));
            };
            progress.set(0.0, "computing the costmap");
            let prepared = prepared_work(&app, image_id, &stored, progress)?;
            let (_, _, summary) =
                compute_costmap(&app, image_id, &stored, &prepared, &context, progress)?;
            Ok(summary)
        }),
    )?;
    Ok(json!({ "job_id": job_id }))
}

fn plan_px(
    app: &App,
    raster: &Costmap,
    image_size: (u32, u32),
    start: (u32, u32),
    goal: (u32, u32),
) -> Result<(PlannedPath, Vec<(f32, f32)>)> {
    let path = app.engine.planner.plan(
        raster,
        app.cfg.cell_size_m,
        pixel_to_cell(start, image_size, raster),
        pixel_to_cell(goal, image_size, raster),
    )?;
    let px = path
        .waypoints_cells
        .iter()
        .map(|&c| cell_to_pixel(c, image_size, raster))
        .collect();
    Ok((path, px))
}

fn path_json(path: &PlannedPath, px: &[(f32, f32)]) -> Value {
    json!({
        "path": px.iter().map(|p| [p.0, p.1]).collect::<Vec<_>>(),
        "cost": path.cost,
        "length_m": path.length_m,
    })
}

/// Queues a plan job on a stored costmap (held weakly until the job runs).
pub(super) fn spawn_plan_job(
    app: &Arc<App>,
    costmap: &Arc<StoredCostmap>,
    image_size: (u32, u32),
    start: (u32, u32),
    goal: (u32, u32),
) -> HttpResult<Value> {
    let weak_app = Arc::downgrade(app);
    let costmap = Arc::downgrade(costmap);
    let job_id = submit(
        app,
        "plan",
        Box::new(move |progress| {
            let (Some(app), Some(costmap)) = (weak_app.upgrade(), costmap.upgrade()) else {
                return Err(gone("costmap"));
            };
            progress.set(0.1, "planning the path");
            let (path, px) = plan_px(&app, costmap.for_planning(), image_size, start, goal)?;
            Ok(path_json(&path, &px))
        }),
    )?;
    Ok(json!({ "job_id": job_id }))
}

/// The inputs of one elicitation round, read from its session.
struct Round {
    contexts: Vec<PreferenceContext>,
    strengths: Vec<f32>,
    pair: usize,
    round: usize,
    total: usize,
    start: (u32, u32),
    goal: (u32, u32),
    intervals: Vec<(f32, f32)>,
    image_id: u64,
}

impl Round {
    fn of(s: &ElicitSession) -> Self {
        let e = &s.elicitation;
        Self {
            contexts: e.candidate_contexts(),
            strengths: e.candidate_strengths(),
            pair: e.current_pair().unwrap_or(0),
            round: e.round(),
            total: e.total_rounds(),
            start: s.start_px,
            goal: s.goal_px,
            intervals: e.intervals().to_vec(),
            image_id: s.image_id,
        }
    }
}

/// One candidate of a round: its JSON, its overlay PNG and its path in image pixels.
struct Candidate {
    json: Value,
    png: Vec<u8>,
    path_px: Vec<(f32, f32)>,
}

/// One candidate of a round: its costmap, path and overlay.
fn propose(
    app: &App,
    round: &Round,
    stored: &StoredImage,
    prepared: &PreparedImage,
    i: usize,
    progress: &Progress,
) -> Result<Candidate> {
    let n = round.contexts.len().max(1);
    let label = |what: &str| format!("candidate {} of {n}: {what}", i + 1);
    progress.set(i as f32 / n as f32, &label("costmap"));
    let (costmap_id, costmap, summary) = compute_costmap(
        app,
        round.image_id,
        stored,
        prepared,
        &round.contexts[i],
        progress,
    )?;
    progress.set((i as f32 + 0.6) / n as f32, &label("path"));
    let size = stored.image.dimensions();
    let (path, px) = plan_px(app, costmap.for_planning(), size, round.start, round.goal)?;
    let centre = |p: (u32, u32)| (p.0 as f32 + 0.5, p.1 as f32 + 0.5);
    let overlay = render_overlay(
        &stored.image,
        &costmap.raster,
        Some(&px),
        Some((centre(round.start), centre(round.goal))),
        &OverlayConfig::default(),
    );
    let mut c = path_json(&path, &px);
    c["strength"] = json!(round.strengths.get(i));
    c["costmap_id"] = json!(costmap_id);
    c["costmap"] = summary;
    Ok(Candidate {
        json: c,
        png: png_bytes_rgb(&overlay)?,
        path_px: px,
    })
}

/// Queues the job that computes the current round's candidates of elicitation `elicit_id`.
pub(super) fn spawn_proposal_job(
    app: &Arc<App>,
    elicit_id: u64,
    session: &Arc<Mutex<ElicitSession>>,
    stored: &Arc<StoredImage>,
) -> HttpResult<u64> {
    let weak_app = Arc::downgrade(app);
    let session: Weak<Mutex<ElicitSession>> = Arc::downgrade(session);
    let image = Arc::downgrade(stored);
    submit(
        app,
        "elicit",
        Box::new(move |progress| {
            let Some(app) = weak_app.upgrade() else {
                return Err(gone("server"));
            };
            let Some(session) = session.upgrade() else {
                return Err(gone("elicitation"));
            };
            let Some(stored) = image.upgrade() else {
                return Err(gone("image"));
            };
            let round = Round::of(&lock(&session));
            // Every candidate is a costmap of the same image: its encoding serves them all.
            let prepared = prepared_work(&app, round.image_id, &stored, progress)?;
            let mut candidates = Vec::new();
            let mut pngs = Vec::new();
            let mut paths = Vec::new();
            for i in 0..round.contexts.len() {
                let mut c = propose(&app, &round, &stored, &prepared, i, progress)?;
                c.json["url"] = json!(format!("/api/elicit/{elicit_id}/candidates/{i}.png"));
                candidates.push(c.json);
                pngs.push(c.png);
                paths.push(c.path_px);
            }
            let all_same = paths.windows(2).all(|w| w[0] == w[1]);
            lock(&session).candidate_pngs = pngs;
            lock(&app.elicits).reweigh(elicit_id);
            Ok(json!({
                "elicit_id": elicit_id,
                "round": round.round,
                "total_rounds": round.total,
                "pair_index": round.pair,
                "intervals": round.intervals,
                "candidates": candidates,
                "all_paths_equal": all_same,
            }))
        }),
    )
}
