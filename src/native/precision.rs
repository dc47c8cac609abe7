//! [`Precision`]: the number format of the native convolutions' weights and inputs (an engine
//! option). Accumulation is fp32 either way.

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};
use crate::native::isa::{Bf16, Isa};

/// The precision of the feature network's and the 3D U-Nets' convolutions
/// ([`crate::engine::EngineOptions`]'s `precision`, `--precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// fp32 weights and inputs.
    #[default]
    Fp32,
    /// bf16 weights and inputs with fp32 accumulation, on CPUs with AVX512_BF16 (native backend
    /// only); softmax, soft-argmax, confidence, the refinement, the visibility network and fusion
    /// stay fp32.
    Bf16,
}

impl Precision {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }

    /// What the kernels at `isa` need to run at this precision: `None` for fp32, the CPU's
    /// AVX512_BF16 proof for bf16, or an error naming what the CPU has.
    pub fn bf16_for(self, isa: Isa) -> Result<Option<Bf16>> {
        match self {
            Self::Fp32 => Ok(None),
            Self::Bf16 => Bf16::for_isa(isa).map(Some),
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Self::Fp32),
            "bf16" => Ok(Self::Bf16),
            _ => Err(Error::InvalidOption {
                name: "precision",
                value: s.into(),
                msg: "expected fp32 or bf16".into(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precisions_parse_and_check_the_cpu() {
        for p in [Precision::Fp32, Precision::Bf16] {
            assert_eq!(p.name().parse::<Precision>().unwrap(), p);
        }
        assert_eq!(" BF16 ".parse::<Precision>().unwrap(), Precision::Bf16);
        let e = "fp16".parse::<Precision>().unwrap_err().to_string();
        assert_eq!(e, "invalid option precision = fp16: expected fp32 or bf16");
        assert_eq!(Precision::default(), Precision::Fp32);
        assert_eq!(Precision::Fp32.bf16_for(Isa::portable()).unwrap(), None);
        assert_eq!(Precision::Bf16.bf16_for(Isa::best()).ok().flatten(), Bf16::here());
        assert!(Precision::Bf16.bf16_for(Isa::portable()).is_err());
    }
}
