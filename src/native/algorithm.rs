//! [`ConvAlgorithm`]: how the native kernels compute the convolutions that have a fast form (an
//! engine option, `--conv`).

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// Direct convolutions everywhere, or Winograd's fast ones in the layers where they met the
/// accuracy goal and paid (docs/performance.md, docs/precision.md; [`crate::engine::EngineOptions`]'s
/// `conv`). fp32 either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvAlgorithm {
    /// Every convolution summed tap by tap (the engine before the option).
    Direct,
    /// Winograd F(m, r) down the kernels' columns in the layers listed in `native::backend`.
    #[default]
    Fast,
}

impl ConvAlgorithm {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Direct => "direct",
            Self::Fast => "fast",
        }
    }
}

impl fmt::Display for ConvAlgorithm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ConvAlgorithm {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "direct" => Ok(Self::Direct),
            "fast" | "winograd" => Ok(Self::Fast),
            _ => Err(Error::InvalidOption {
                name: "conv",
                value: s.into(),
                msg: "expected direct or fast".into(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn algorithms_parse() {
        for a in [ConvAlgorithm::Direct, ConvAlgorithm::Fast] {
            assert_eq!(a.name().parse::<ConvAlgorithm>().unwrap(), a);
        }
        assert_eq!(" Direct ".parse::<ConvAlgorithm>().unwrap(), ConvAlgorithm::Direct);
        let e = "fft".parse::<ConvAlgorithm>().unwrap_err().to_string();
        assert_eq!(e, "invalid option conv = fft: expected direct or fast");
        assert_eq!(ConvAlgorithm::default(), ConvAlgorithm::Fast);
    }
}
