//! The context refinement's settings as flags, shared by `score --refine` and `eval`.

/// Settings of `spacer_model::refine_costmap` (defaults: `spacer_model::RefineConfig`).
#[derive(clap::Args, Debug, Clone)]
pub(crate) struct RefineArgs {
    /// Softmax scale of the refinement's cell-to-patch assignment.
    #[arg(long, default_value_t = spacer_model::RefineConfig::default().scale)]
    refine_scale: f32,
    /// Weight of the network's own terrain levels in the refinement (lambda).
    #[arg(long, default_value_t = spacer_model::RefineConfig::default().prior_weight)]
    refine_prior: f64,
    /// Cosine of the refinement's "none of these" option (default: none).
    #[arg(long)]
    refine_gate: Option<f32>,
    /// Share of the network's variation inside each terrain that the refinement keeps (gamma).
    #[arg(long, default_value_t = spacer_model::RefineConfig::default().detail)]
    refine_detail: f32,
    /// Pixel-level assignment of the refinement: the width of the cost likelihood as a share
    /// of the costmap's standard deviation (default: off, the latent grid's weights).
    #[arg(long)]
    refine_sharpen: Option<f32>,
    /// Colour-guided assignment of the refinement: the width of the colour kernel on RGB in
    /// [0, 1] (default: off).
    #[arg(long)]
    refine_colour: Option<f32>,
}

impl RefineArgs {
    /// The refinement's settings.
    pub(crate) fn config(&self) -> spacer_model::RefineConfig {
        spacer_model::RefineConfig {
            scale: self.refine_scale,
            prior_weight: self.refine_prior,
            gate: self.refine_gate,
            detail: self.refine_detail,
            sharpen: self.refine_sharpen,
            colour: self.refine_colour,
        }
    }

    /// The flags that differ from the defaults, as typed (for reports).
    pub(crate) fn flags(&self) -> Vec<String> {
        let d = spacer_model::RefineConfig::default();
        let c = self.config();
        let mut out = Vec::new();
        if c.scale != d.scale {
            out.extend(["--refine-scale".into(), c.scale.to_string()]);
        }
        if c.prior_weight != d.prior_weight {
            out.extend(["--refine-prior".into(), c.prior_weight.to_string()]);
        }
        if let Some(g) = c.gate {
            out.extend(["--refine-gate".into(), g.to_string()]);
        }
        if c.detail != d.detail {
            out.extend(["--refine-detail".into(), c.detail.to_string()]);
        }
        if let Some(s) = c.sharpen {
            out.extend(["--refine-sharpen".into(), s.to_string()]);
        }
        if let Some(s) = c.colour {
            out.extend(["--refine-colour".into(), s.to_string()]);
        }
        out
    }
}
