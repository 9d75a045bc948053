//! The costmap methods compared: SPACER, ordering-only SPACER, nearest patch, nearest colour,
//! the segmentation baseline (weighted and argmax cost assignment) and the oracle.

use std::time::Instant;

use candle_core::Tensor;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use spacer_model::{AnchorNet, Spacer};
use spacer_nn::TinyAutoencoder;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::clicks::{to_preference_context, SimulatedContext};
use crate::dataset::EvalImage;
use crate::error::{Error, Result};
use crate::raster::oracle_costmap;
use crate::segmentation::SegmentationBaseline;
use crate::settings::ClassCosts;

/// The methods, in table order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MethodId {
    /// Labels at the latent grid with the true costs (a lower bound on error).
    Oracle,
    /// SPACER as shipped: the context-anchored costmap ([`spacer_model::AnchorNet`]).
    Spacer,
    /// The paper's network (latent UNet and frozen decoder) with the operator's context.
    SpacerPaper,
    /// The paper network's costmap after the training-free context refinement
    /// ([`spacer_model::refine_costmap`], default settings): the gaps between the context's
    /// terrains set to the ones its strengths ask for.
    SpacerRefined,
    /// The paper's network with every strength set to 1 (PACER-like: the ordering only).
    OrderingOnly,
    /// Training-free nearest patch in the frozen encoder's latent space.
    NearestPatch,
    /// Training-free nearest colour: each pixel takes the cost of the clicked patch of nearest
    /// mean RGB.
    NearestColour,
    /// Segmentation baseline, probability-weighted cost assignment.
    SegWeighted,
    /// Segmentation baseline, argmax cost assignment.
    SegArgmax,
}

impl MethodId {
    /// Every method, in table order.
    pub(crate) const ALL: [MethodId; 9] = [
        MethodId::Oracle,
        MethodId::Spacer,
        MethodId::SpacerPaper,
        MethodId::SpacerRefined,
        MethodId::OrderingOnly,
        MethodId::NearestPatch,
        MethodId::NearestColour,
        MethodId::SegWeighted,
        MethodId::SegArgmax,
    ];

    /// The name in tables; `*` marks methods given more information than SPACER.
    pub fn label(self) -> &'static str {
        match self {
            MethodId::Oracle => "Oracle (labels at latent grid) *",
            MethodId::Spacer => "SPACER (context-anchored)",
            MethodId::SpacerPaper => "SPACER, paper network",
            MethodId::SpacerRefined => "Paper network + context refinement",
            MethodId::OrderingOnly => "Ordering-only (PACER-like)",
            MethodId::NearestPatch => "Nearest patch (training-free)",
            MethodId::NearestColour => "Nearest colour (training-free)",
            MethodId::SegWeighted => "Segmentation (weighted) *",
            MethodId::SegArgmax => "Segmentation (argmax) *",
        }
    }

    /// A short name for files and figures.
    pub(crate) fn short(self) -> &'static str {
        match self {
            MethodId::Oracle => "oracle",
            MethodId::Spacer => "spacer",
            MethodId::SpacerPaper => "spacer-paper",
            MethodId::SpacerRefined => "spacer-ref",
            MethodId::OrderingOnly => "ordering-only",
            MethodId::NearestPatch => "nearest-patch",
            MethodId::NearestColour => "nearest-colour",
            MethodId::SegWeighted => "seg-weighted",
            MethodId::SegArgmax => "seg-argmax",
        }
    }

    /// The method of a [`MethodId::short`] name.
    pub(crate) fn from_short(name: &str) -> Option<MethodId> {
        MethodId::ALL.into_iter().find(|m| m.short() == name)
    }

    /// Parses a comma-separated list of short names (`nearest-patch,nearest-colour`) into
    /// methods in table order, without repeats.
    pub fn parse_list(list: &str) -> Result<Vec<MethodId>> {
        let mut wanted = Vec::new();
        for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            let Some(m) = MethodId::from_short(name) else {
                let known: Vec<&str> = MethodId::ALL.iter().map(|m| m.short()).collect();
                return Err(Error::Config(format!(
                    "unknown method `{name}`: use a comma-separated list of {}",
                    known.join(", ")
                )));
            };
            wanted.push(m);
        }
        if wanted.is_empty() {
            return Err(Error::Config("no method given".into()));
        }
        Ok(MethodId::ALL
            .into_iter()
            .filter(|m| wanted.contains(m))
            .collect())
    }

    /// Whether the method needs the paper network's checkpoint.
    pub(crate) fn needs_spacer(self) -> bool {
        matches!(
            self,
            MethodId::SpacerPaper | MethodId::SpacerRefined | MethodId::OrderingOnly
        )
    }

    /// Whether the method needs the context-anchored checkpoint.
    pub(crate) fn needs_anchor(self) -> bool {
        self == MethodId::Spacer
    }

    /// Whether the method needs the trained segmentation baseline.
    pub(crate) fn needs_segmentation(self) -> bool {
        matches!(self, MethodId::SegWeighted | MethodId::SegArgmax)
    }
}

/// Everything the methods need, loaded once.
pub(crate) struct MethodSet<'a> {
    /// The frozen autoencoder (nearest patch, segmentation).
    pub vae: &'a TinyAutoencoder,
    /// The paper's network, if its checkpoint exists.
    pub spacer: Option<&'a Spacer>,
    /// The context-anchored costmap, if its checkpoint exists.
    pub anchor: Option<&'a AnchorNet>,
    /// The segmentation baseline, if it could be trained.
    pub seg: Option<&'a SegmentationBaseline>,
    /// The Bradley-Terry model of the checkpoint (or of the synthetic data).
    pub bt: BradleyTerry,
    /// Settings of [`MethodId::SpacerRefined`].
    pub refine: spacer_model::RefineConfig,
}

/// The inputs of one costmap query.
pub(crate) struct Query<'a> {
    /// The labelled image (labels only reach the oracle).
    pub image: &'a EvalImage,
    /// The image's frozen-encoder latents `(1, h/8, w/8, c)`.
    pub latents: &'a Tensor,
    /// The simulated operator's context.
    pub context: &'a SimulatedContext,
    /// The setting's ground-truth class costs (the oracle's costs, and the costs of the clicked
    /// patches for the segmentation baseline).
    pub costs: &'a ClassCosts,
}

/// One method's costmap and how long it took.
#[derive(Debug, Clone)]
pub(crate) struct MethodOutput {
    /// Which method.
    pub method: MethodId,
    /// The costmap at the image's size, row-major (raw: not yet normalised).
    pub costs: Vec<f32>,
    /// Wall time of the query in seconds.
    pub seconds: f64,
}

impl MethodSet<'_> {
    /// Which methods can run (the others are reported missing).
    pub(crate) fn available(&self) -> Vec<MethodId> {
        MethodId::ALL
            .into_iter()
            .filter(|m| {
                (!m.needs_spacer() || self.spacer.is_some())
                    && (!m.needs_anchor() || self.anchor.is_some())
                    && (!m.needs_segmentation() || self.seg.is_some())
            })
            .collect()
    }

    /// Runs the requested methods on one query. The two segmentation variants share one
    /// network pass; each is charged the full time.
    pub(crate) fn run(&self, q: &Query<'_>, methods: &[MethodId]) -> Result<Vec<MethodOutput>> {
        let (w, h) = q.image.image.dimensions();
        let ctx = to_preference_context(q.context)?;
        let mut out = Vec::with_capacity(methods.len());
        let mut seg_cache: Option<(Vec<f32>, Vec<f32>, f64)> = None;
        // SPACER's own costmap and its time, shared with the refined variant.
        let mut spacer_cache: Option<(spacer_model::Costmap, f64)> = None;
        for &m in methods {
            let t0 = Instant::now();
            let costs = match m {
                MethodId::Oracle => oracle_costmap(&q.image.labels, &q.costs.lut(), 8),
                MethodId::OrderingOnly => {
                    let Some(spacer) = self.spacer else { continue };
                    let ctx = to_preference_context(&q.context.with_uniform_strength(1.0))?;
                    spacer
                        .costmap(&q.image.image, &ctx)
                        .map_err(|e| method_error(m, q, e))?
                        .into_costs()
                }
                MethodId::Spacer => {
                    let Some(anchor) = self.anchor else { continue };
                    anchor
                        .costmap_from_latents(self.vae, &q.image.image, q.latents, &ctx, &self.bt)
                        .map_err(|e| method_error(m, q, e))?
                        .into_costs()
                }
                MethodId::SpacerPaper | MethodId::SpacerRefined => {
                    out.extend(self.paper_output(m, q, &ctx, t0, &mut spacer_cache)?);
                    continue;
                }
                MethodId::NearestPatch => spacer_model::nearest_patch_costmap_from_latents(
                    self.vae,
                    q.latents,
                    (w, h),
                    &ctx,
                    &self.bt,
                )
                .map_err(|e| method_error(m, q, e))?
                .into_costs(),
                MethodId::NearestColour => {
                    crate::baselines::nearest_colour_costmap(&q.image.image, &ctx, &self.bt)
                        .map_err(|e| method_error(m, q, e))?
                }
                MethodId::SegWeighted | MethodId::SegArgmax => {
                    out.extend(self.seg_output(m, q, t0, &mut seg_cache)?);
                    continue;
                }
            };
            if costs.len() != (w * h) as usize {
                return Err(method_error(
                    m,
                    q,
                    format!("costmap has {} values for a {w}x{h} image", costs.len()),
                ));
            }
            out.push(MethodOutput {
                method: m,
                costs,
                seconds: t0.elapsed().as_secs_f64(),
            });
        }
        Ok(out)
    }
    /// The paper's network (`SpacerPaper`) or its refined costmap (`SpacerRefined`) on one
    /// query; the network's costmap and its time, counted from `t0`, are computed once per
    /// query into `cache`. `None` when the network is not loaded.
    fn paper_output(
        &self,
        m: MethodId,
        q: &Query<'_>,
        ctx: &PreferenceContext,
        t0: Instant,
        cache: &mut Option<(spacer_model::Costmap, f64)>,
    ) -> Result<Option<MethodOutput>> {
        let Some(spacer) = self.spacer else {
            return Ok(None);
        };
        if cache.is_none() {
            let c = spacer
                .costmap(&q.image.image, ctx)
                .map_err(|e| method_error(m, q, e))?;
            *cache = Some((c, t0.elapsed().as_secs_f64()));
        }
        let Some((costmap, spacer_s)) = cache.as_ref() else {
            return Ok(None);
        };
        if m == MethodId::SpacerPaper {
            return Ok(Some(MethodOutput {
                method: m,
                costs: costmap.costs().to_vec(),
                seconds: *spacer_s,
            }));
        }
        let t1 = Instant::now();
        let refined = spacer_model::refine_costmap_guided(
            Some(self.vae),
            &q.image.image,
            q.latents,
            costmap,
            ctx,
            &self.bt,
            &self.refine,
        )
        .map_err(|e| method_error(m, q, e))?;
        Ok(Some(MethodOutput {
            method: m,
            costs: refined.into_costs(),
            seconds: spacer_s + t1.elapsed().as_secs_f64(),
        }))
    }

    /// One segmentation variant on one query; the network's pass (both variants and its time,
    /// counted from `t0`) is computed once per query into `cache`. `None` when the baseline
    /// is not trained.
    fn seg_output(
        &self,
        m: MethodId,
        q: &Query<'_>,
        t0: Instant,
        cache: &mut Option<(Vec<f32>, Vec<f32>, f64)>,
    ) -> Result<Option<MethodOutput>> {
        let (w, h) = q.image.image.dimensions();
        let Some(seg) = self.seg else {
            return Ok(None);
        };
        if cache.is_none() {
            let clicks: Vec<_> = q
                .context
                .clicks()
                .into_iter()
                .filter_map(|c| q.costs.unit_cost(c.class_id).map(|cost| (c, cost)))
                .collect();
            let (cw, ch, weighted, argmax) = seg.cell_costs(q.latents, &clicks)?;
            let up =
                |v: &[f32]| spacer_model::upsample_latent_grid(v, cw, ch, w as usize, h as usize);
            *cache = Some((up(&weighted), up(&argmax), t0.elapsed().as_secs_f64()));
        }
        let Some((weighted, argmax, secs)) = cache.as_ref() else {
            return Ok(None);
        };
        Ok(Some(MethodOutput {
            method: m,
            costs: if m == MethodId::SegWeighted {
                weighted.clone()
            } else {
                argmax.clone()
            },
            seconds: *secs,
        }))
    }
}

/// The error of method `m` on query `q`.
fn method_error(
    m: MethodId,
    q: &Query<'_>,
    source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
) -> Error {
    Error::Method {
        method: m.label().to_string(),
        image: q.image.stem.clone(),
        source: source.into(),
    }
}

/// Encodes an evaluation image once for the methods that work on latents.
pub(crate) fn encode_for_methods(vae: &TinyAutoencoder, image: &RgbImage) -> Result<Tensor> {
    crate::segmentation::encode_image(vae, image)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_names_round_trip_and_lists_parse() {
        for m in MethodId::ALL {
            assert_eq!(MethodId::from_short(m.short()), Some(m));
        }
        let l = MethodId::parse_list("nearest-colour, nearest-patch,nearest-colour").expect("list");
        assert_eq!(l, vec![MethodId::NearestPatch, MethodId::NearestColour]);
        let e = MethodId::parse_list("nearest-patch,pacer").expect_err("unknown");
        assert!(e.to_string().contains("`pacer`") && e.to_string().contains("nearest-colour"));
        assert!(MethodId::parse_list(" , ").is_err());
    }
}
