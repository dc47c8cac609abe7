//! Which instruction set the native kernels run with: [`CpuLevel`] is what the caller asks for
//! (an engine option), [`Isa`] a level this CPU has, the only thing the kernels accept.

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// The instruction set the native kernels are asked to use ([`crate::engine::EngineOptions`]'s
/// `cpu_level`, `--cpu-level`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CpuLevel {
    /// The best this CPU has: AVX-512, else AVX2 with FMA, else portable code.
    #[default]
    Auto,
    /// AVX-512 (F and DQ) kernels.
    Avx512,
    /// AVX2 + FMA kernels (they also run on AVX-512 CPUs, so they can be tested there).
    Avx2,
    /// No vector instructions beyond the baseline of the target (slow; for checks).
    Portable,
}

impl CpuLevel {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::Portable => "portable",
        }
    }

    /// The instruction set this level means here, or an error naming what the CPU lacks.
    pub fn isa(self) -> Result<Isa> {
        self.pick(has).map(|level| Isa { level })
    }

    /// [`CpuLevel::isa`] on a CPU that has the levels `has` says.
    fn pick(self, has: impl Fn(Level) -> bool) -> Result<Level> {
        let best = [Level::Avx512, Level::Avx2].into_iter().find(|&l| has(l)).unwrap_or(Level::Portable);
        let level = match self {
            Self::Auto => return Ok(best),
            Self::Avx512 => Level::Avx512,
            Self::Avx2 => Level::Avx2,
            Self::Portable => Level::Portable,
        };
        if has(level) {
            return Ok(level);
        }
        Err(Error::InvalidOption {
            name: "cpu_level",
            value: self.name().into(),
            msg: format!(
                "this CPU lacks {}; its best is {} (use --cpu-level auto or {})",
                match level {
                    Level::Avx512 => "AVX-512 (F and DQ)",
                    _ => "AVX2 with FMA",
                },
                Isa { level: best },
                best.name()
            ),
        })
    }
}

impl fmt::Display for CpuLevel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for CpuLevel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().replace('-', "").as_str() {
            "auto" => Ok(Self::Auto),
            "avx512" => Ok(Self::Avx512),
            "avx2" => Ok(Self::Avx2),
            "portable" => Ok(Self::Portable),
            _ => Err(Error::InvalidOption {
                name: "cpu_level",
                value: s.into(),
                msg: "expected auto, avx512, avx2 or portable".into(),
            }),
        }
    }
}

/// A resolved level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Level {
    Avx512,
    Avx2,
    Portable,
}

impl Level {
    fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::Portable => "portable",
        }
    }
}

/// An instruction set this CPU supports. Only [`Isa::best`], [`CpuLevel::isa`] and
/// [`Isa::portable`] (which check the CPU) make one, so code compiled for `Isa::level` may run wherever an `Isa` exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Isa {
    level: Level,
}

impl Isa {
    /// The best level this CPU has.
    pub fn best() -> Self {
        Self { level: CpuLevel::Auto.pick(has).unwrap_or(Level::Portable) }
    }

    /// The portable level (every CPU has it).
    pub fn portable() -> Self {
        Self { level: Level::Portable }
    }

    pub(crate) fn level(self) -> Level {
        self.level
    }

    /// Whether the native kernels have vector code for this level (AVX-512 or AVX2 + FMA).
    pub fn is_vector(self) -> bool {
        self.level != Level::Portable
    }
}

#[cfg(test)]
impl Isa {
    /// Every level this CPU has, best first.
    pub(crate) fn here() -> Vec<Self> {
        [Level::Avx512, Level::Avx2, Level::Portable]
            .into_iter()
            .filter(|&level| has(level))
            .map(|level| Self { level })
            .collect()
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self.level {
            Level::Avx512 => "AVX-512",
            Level::Avx2 => "AVX2+FMA",
            Level::Portable => "portable code",
        })
    }
}

/// Proof that this CPU has AVX512_BF16 (with AVX-512 F, BW and DQ), which the bf16 convolution
/// tiles need: only [`Bf16::here`] and [`Bf16::for_isa`] (which check the CPU) make one, so
/// weights holding one may run those tiles wherever they exist.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16(());

impl Bf16 {
    /// The proof, where this CPU has AVX512_BF16.
    pub fn here() -> Option<Self> {
        has_bf16().then_some(Self(()))
    }

    /// The proof for kernels running at `isa`: an error naming what the CPU has when it lacks
    /// AVX512_BF16, or when `isa` is below AVX-512 (`--cpu-level avx2` or `portable`).
    pub fn for_isa(isa: Isa) -> Result<Self> {
        Self::pick(isa, has_bf16())
    }

    fn pick(isa: Isa, cpu_has: bool) -> Result<Self> {
        let best = Isa::best();
        if !cpu_has {
            return Err(Error::InvalidOption {
                name: "precision",
                value: "bf16".into(),
                msg: format!(
                    "this CPU lacks AVX512_BF16 (it has {}{}); use --precision fp32",
                    best,
                    if best.level == Level::Avx512 { " without BF16" } else { "" }
                ),
            });
        }
        if isa.level != Level::Avx512 {
            return Err(Error::InvalidOption {
                name: "precision",
                value: "bf16".into(),
                msg: format!(
                    "bf16 runs on the AVX-512 kernels, not on {isa} (use --cpu-level auto or avx512 \
                     with --precision bf16, or --precision fp32)"
                ),
            });
        }
        Ok(Self(()))
    }
}

fn has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has(Level::Avx512)
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn has(level: Level) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        match level {
            Level::Avx512 => {
                avx2 && std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512dq")
            }
            Level::Avx2 => avx2,
            Level::Portable => true,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        level == Level::Portable
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_parse_and_resolve() {
        for l in [CpuLevel::Auto, CpuLevel::Avx512, CpuLevel::Avx2, CpuLevel::Portable] {
            assert_eq!(l.name().parse::<CpuLevel>().unwrap(), l);
        }
        assert_eq!("AVX-512".parse::<CpuLevel>().unwrap(), CpuLevel::Avx512);
        let e = "sse9".parse::<CpuLevel>().unwrap_err().to_string();
        assert!(e.contains("cpu_level") && e.contains("avx2"), "{e}");
        assert_eq!(CpuLevel::Auto.isa().unwrap(), Isa::best());
        assert_eq!(CpuLevel::Portable.isa().unwrap(), Isa::portable());
        // A level is granted exactly when the CPU has it, and refused with a named error.
        for (l, level) in [(CpuLevel::Avx512, Level::Avx512), (CpuLevel::Avx2, Level::Avx2)] {
            match l.isa() {
                Ok(isa) => assert!(has(level) && isa.level() == level),
                Err(e) => {
                    assert!(!has(level));
                    let e = e.to_string();
                    assert!(e.contains("cpu_level") && e.contains("lacks"), "{e}");
                }
            }
        }
        if has(Level::Avx512) {
            assert_eq!(Isa::best().level(), Level::Avx512);
        }
    }

    /// What each level resolves to on CPUs with every level, AVX2 only and neither.
    #[test]
    fn levels_on_other_cpus() {
        let all = |_: Level| true;
        let avx2 = |l: Level| l != Level::Avx512;
        let none = |l: Level| l == Level::Portable;
        assert_eq!(CpuLevel::Auto.pick(all).unwrap(), Level::Avx512);
        assert_eq!(CpuLevel::Avx2.pick(all).unwrap(), Level::Avx2);
        assert_eq!(CpuLevel::Auto.pick(avx2).unwrap(), Level::Avx2);
        assert_eq!(CpuLevel::Auto.pick(none).unwrap(), Level::Portable);
        assert_eq!(CpuLevel::Portable.pick(none).unwrap(), Level::Portable);
        let e = CpuLevel::Avx512.pick(avx2).unwrap_err().to_string();
        assert_eq!(
            e,
            "invalid option cpu_level = avx512: this CPU lacks AVX-512 (F and DQ); its best is AVX2+FMA \
             (use --cpu-level auto or avx2)"
        );
        let e = CpuLevel::Avx2.pick(none).unwrap_err().to_string();
        assert!(e.contains("lacks AVX2 with FMA") && e.contains("portable"), "{e}");
        assert!(CpuLevel::Avx512.pick(none).is_err());
    }

    /// bf16 is granted exactly on a CPU with AVX512_BF16 at the AVX-512 level, else refused
    /// with a named error that says what the CPU has.
    #[test]
    fn bf16_is_granted_only_with_the_instructions() {
        let avx512 = Isa { level: Level::Avx512 };
        let avx2 = Isa { level: Level::Avx2 };
        assert!(Bf16::pick(avx512, true).is_ok());
        let e = Bf16::pick(avx512, false).unwrap_err().to_string();
        assert!(e.starts_with("invalid option precision = bf16: this CPU lacks AVX512_BF16 (it has "), "{e}");
        assert!(e.contains(&Isa::best().to_string()) && e.contains("--precision fp32"), "{e}");
        let e = Bf16::pick(avx2, true).unwrap_err().to_string();
        assert!(e.contains("not on AVX2+FMA") && e.contains("--cpu-level"), "{e}");
        assert!(Bf16::pick(Isa::portable(), true).is_err());
        assert_eq!(Bf16::here().is_some(), has_bf16());
        assert_eq!(Bf16::for_isa(Isa::best()).is_ok(), has_bf16());
    }
}
