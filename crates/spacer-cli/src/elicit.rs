//! Strength elicitation without numbers (the paper's draft section "Inferring Strengths"): the
//! operator gives only an ordering (pairs, preferred first); the tool proposes paths planned
//! with a few candidate strengths for one pair at a time, the operator picks the best path, and
//! the pick narrows that pair's strength interval. Over a few rounds per pair this is a search
//! that shrinks each interval by the number of candidates per pick (2 candidates: a binary
//! search). The result is a full context with strengths.

use spacer_prefs::PreferenceContext;

use crate::{Error, Result};

/// Parameters of an elicitation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ElicitConfig {
    /// Candidate strengths proposed each round (2 to 5).
    pub n_candidates: usize,
    /// Rounds spent on each pair.
    pub rounds_per_pair: usize,
}

impl Default for ElicitConfig {
    fn default() -> Self {
        Self {
            n_candidates: 3,
            rounds_per_pair: 2,
        }
    }
}

/// The state of one elicitation: a strength interval per pair, narrowed by the operator's picks.
#[derive(Debug, Clone)]
pub struct Elicitation {
    context: PreferenceContext,
    intervals: Vec<(f32, f32)>,
    round: usize,
    cfg: ElicitConfig,
    history: Vec<Pick>,
}

/// One answered round.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Pick {
    /// The round (0-based).
    pub round: usize,
    /// The pair refined in that round.
    pub pair_index: usize,
    /// The strength picked.
    pub strength_chosen: f32,
    /// Index of the candidate picked.
    pub candidate_index: usize,
}

impl Elicitation {
    /// Starts an elicitation over `ordered` (its strengths are ignored: every pair starts at
    /// the interval [0, 1]).
    pub fn new(ordered: PreferenceContext, cfg: ElicitConfig) -> Result<Self> {
        ordered.validate(None)?;
        if !(2..=5).contains(&cfg.n_candidates) {
            return Err(Error::invalid(
                "candidates",
                format!("{} candidates per round; give 2 to 5", cfg.n_candidates),
            ));
        }
        if !(1..=8).contains(&cfg.rounds_per_pair) {
            return Err(Error::invalid(
                "rounds",
                format!("{} rounds per pair; give 1 to 8", cfg.rounds_per_pair),
            ));
        }
        let intervals = vec![(0.0, 1.0); ordered.len()];
        Ok(Self {
            context: ordered,
            intervals,
            round: 0,
            cfg,
            history: Vec::new(),
        })
    }

    /// Rounds in all (pairs times rounds per pair).
    pub fn total_rounds(&self) -> usize {
        self.intervals.len() * self.cfg.rounds_per_pair
    }

    /// The current round (0-based); equals [`Self::total_rounds`] when done.
    pub fn round(&self) -> usize {
        self.round
    }

    /// Whether every round has been answered.
    pub(crate) fn is_done(&self) -> bool {
        self.round >= self.total_rounds()
    }

    /// The pair this round refines (pairs take turns), `None` when done.
    pub fn current_pair(&self) -> Option<usize> {
        (!self.is_done()).then(|| self.round % self.intervals.len())
    }

    /// The strength interval of each pair.
    pub(crate) fn intervals(&self) -> &[(f32, f32)] {
        &self.intervals
    }

    /// The answered rounds.
    pub(crate) fn history(&self) -> &[Pick] {
        &self.history
    }

    /// The candidate strengths of this round: the centres of `n_candidates` equal parts of the
    /// current pair's interval. Empty when done.
    pub fn candidate_strengths(&self) -> Vec<f32> {
        let Some(pair) = self.current_pair() else {
            return Vec::new();
        };
        let (lo, hi) = self.intervals[pair];
        let n = self.cfg.n_candidates;
        (0..n)
            .map(|i| lo + (i as f32 + 0.5) * (hi - lo) / n as f32)
            .collect()
    }

    /// The context of each candidate: the current pair at the candidate strength, every other
    /// pair at the centre of its interval.
    pub fn candidate_contexts(&self) -> Vec<PreferenceContext> {
        let Some(pair) = self.current_pair() else {
            return Vec::new();
        };
        self.candidate_strengths()
            .into_iter()
            .map(|s| {
                let mut ctx = self.estimate();
                ctx.pairs[pair].strength = s;
                ctx
            })
            .collect()
    }

    /// Records the operator's pick: the current pair's interval becomes the part around the
    /// picked candidate, and the next round starts.
    pub fn choose(&mut self, candidate_index: usize) -> Result<()> {
        let Some(pair) = self.current_pair() else {
            return Err(Error::invalid(
                "choice",
                "the elicitation is finished; save the context or start a new one",
            ));
        };
        let n = self.cfg.n_candidates;
        if candidate_index >= n {
            return Err(Error::invalid(
                "choice",
                format!(
                    "candidate {candidate_index} does not exist; pick 0 to {}",
                    n - 1
                ),
            ));
        }
        let strength_chosen = self.candidate_strengths()[candidate_index];
        let (lo, hi) = self.intervals[pair];
        let part = (hi - lo) / n as f32;
        self.intervals[pair] = (
            lo + candidate_index as f32 * part,
            lo + (candidate_index + 1) as f32 * part,
        );
        self.history.push(Pick {
            round: self.round,
            pair_index: pair,
            strength_chosen,
            candidate_index,
        });
        self.round += 1;
        Ok(())
    }

    /// The context with every pair's strength at the centre of its interval.
    pub fn estimate(&self) -> PreferenceContext {
        let mut ctx = self.context.clone();
        for (pair, (lo, hi)) in ctx.pairs.iter_mut().zip(&self.intervals) {
            pair.strength = ((lo + hi) / 2.0).clamp(0.0, 1.0);
        }
        ctx
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use spacer_prefs::{Patch, ScaledPreference};

    fn ordered(n: usize) -> PreferenceContext {
        PreferenceContext {
            pairs: (0..n)
                .map(|i| {
                    ScaledPreference::new(
                        Patch::rect(0, i as u32 * 10, 4, 4),
                        Patch::rect(50, i as u32 * 10, 4, 4),
                        0.5,
                    )
                })
                .collect(),
        }
    }

    /// An operator whose hidden strengths are `truth` and who picks the candidate closest to
    /// them converges to within the final interval width.
    #[test]
    fn simulated_operator_converges() {
        for n_candidates in 2..=4 {
            let truth = [0.83f32, 0.12, 0.47];
            let cfg = ElicitConfig {
                n_candidates,
                rounds_per_pair: 4,
            };
            let mut e = Elicitation::new(ordered(3), cfg).expect("start");
            while let Some(pair) = e.current_pair() {
                let pick = e
                    .candidate_strengths()
                    .iter()
                    .enumerate()
                    .min_by(|a, b| {
                        (a.1 - truth[pair])
                            .abs()
                            .total_cmp(&(b.1 - truth[pair]).abs())
                    })
                    .map(|(i, _)| i)
                    .expect("candidates");
                e.choose(pick).expect("choose");
            }
            let width = 1.0 / (n_candidates as f32).powi(4);
            for (p, t) in e.estimate().pairs.iter().zip(truth) {
                assert!(
                    (p.strength - t).abs() <= width / 2.0 + 1e-6,
                    "{n_candidates}: {} vs {t}",
                    p.strength
                );
            }
            assert_eq!(e.history().len(), 12);
            assert!(e.choose(0).is_err());
        }
    }

    #[test]
    fn candidates_vary_only_the_current_pair() {
        let e = Elicitation::new(ordered(2), ElicitConfig::default()).expect("start");
        let ctxs = e.candidate_contexts();
        assert_eq!(ctxs.len(), 3);
        let s: Vec<f32> = ctxs.iter().map(|c| c.pairs[0].strength).collect();
        assert!(s[0] < s[1] && s[1] < s[2]);
        assert!(ctxs.iter().all(|c| c.pairs[1].strength == 0.5));
    }

    #[test]
    fn bad_config_and_choice_are_errors() {
        let bad = ElicitConfig {
            n_candidates: 9,
            rounds_per_pair: 2,
        };
        assert!(Elicitation::new(ordered(1), bad).is_err());
        let mut e = Elicitation::new(ordered(1), ElicitConfig::default()).expect("start");
        assert!(e.choose(3).is_err());
    }
}
