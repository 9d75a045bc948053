//! The inference precision flag, shared by `spacer` and the xtask tasks that make costmaps.

use spacer_nn::FrozenPrecision;

/// Which precision the frozen autoencoder's convolutions multiply in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PrecisionChoice {
    /// int8 where the CPU has AVX-512 VNNI, else bf16 where it has AVX-512 BF16, else f32
    /// (`SPACER_FROZEN_BF16=0|1` overrides).
    #[default]
    Auto,
    /// f32 products everywhere.
    F32,
    /// bf16 products with f32 accumulation (f32 on a CPU without AVX-512 BF16).
    Bf16,
    /// int8 products for the encoder's convolutions on CPUs with AVX-512 VNNI, every other
    /// frozen convolution as `bf16`.
    Int8,
}

/// The `--precision` flag.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct PrecisionFlag {
    /// Precision of the frozen autoencoder at inference: `auto` (int8 for the encoder where the
    /// CPU has AVX-512 VNNI, else bf16 where it has AVX-512 BF16; docs/KERNELS.md, "int8 at
    /// inference"), `f32`, `bf16` or `int8`.
    #[arg(long, value_enum, default_value_t = PrecisionChoice::Auto, global = true)]
    pub precision: PrecisionChoice,
}

impl PrecisionFlag {
    /// The precision this flag selects on this machine.
    pub fn resolve(self) -> FrozenPrecision {
        spacer_nn::inference_precision(match self.precision {
            PrecisionChoice::Auto => None,
            PrecisionChoice::F32 => Some(FrozenPrecision::F32),
            PrecisionChoice::Bf16 => Some(FrozenPrecision::Bf16),
            PrecisionChoice::Int8 => Some(FrozenPrecision::Int8),
        })
    }

    /// Selects the precision for the rest of the process and returns it.
    pub fn apply(self) -> FrozenPrecision {
        let p = self.resolve();
        spacer_nn::set_frozen_precision(p);
        tracing::debug!(precision = ?p, "frozen layers' precision");
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_explicit_choice_wins_and_auto_follows_the_cpu() {
        let f32 = PrecisionFlag {
            precision: PrecisionChoice::F32,
        };
        let bf16 = PrecisionFlag {
            precision: PrecisionChoice::Bf16,
        };
        let int8 = PrecisionFlag {
            precision: PrecisionChoice::Int8,
        };
        assert_eq!(f32.resolve(), FrozenPrecision::F32);
        assert_eq!(bf16.resolve(), FrozenPrecision::Bf16);
        assert_eq!(int8.resolve(), FrozenPrecision::Int8);
        if std::env::var(spacer_nn::FROZEN_BF16_ENV).is_err() {
            let auto = PrecisionFlag::default().resolve();
            let want = if spacer_nn::int8_supported() {
                FrozenPrecision::Int8
            } else if spacer_nn::bf16_supported() {
                FrozenPrecision::Bf16
            } else {
                FrozenPrecision::F32
            };
            assert_eq!(auto, want);
        }
    }
}
