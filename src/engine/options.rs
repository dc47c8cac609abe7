//! What the caller chooses: [`EngineOptions`] (validated by [`EngineOptions::validate`]) and, for
//! benchmarks and experiments, [`Tuning`]. The library reads no environment variables.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use crate::error::{Error, Result};
use crate::onnx::device::Device;
use crate::onnx::runtime::SessionOptions;

/// How images are brought to the network's size (both sides multiples of 64).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Resolution {
    /// Scale so the long side is at most this many pixels, then round each side down to a
    /// multiple of 64 (intrinsics scaled to match).
    MaxSize(u32),
    /// Resize to exactly `width x height` (multiples of 64).
    Exact(u32, u32),
    /// Keep the pixels (scaled down only past `max_size`) and pad bottom/right with zeros to a
    /// multiple of 64; outputs are cropped back.
    Pad { max_size: Option<u32> },
}

/// Which implementation computes the network's parts (see [`crate::engine::Backend`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendKind {
    /// [`BackendKind::Native`] where the CPU has AVX-512 or AVX2 + FMA, else [`BackendKind::Onnx`].
    #[default]
    Auto,
    /// The engine's own kernels ([`crate::native`]); at the level of [`EngineOptions::cpu_level`].
    Native,
    /// The exported graphs through ONNX Runtime ([`crate::onnx`]).
    Onnx,
}

impl BackendKind {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Native => "native",
            Self::Onnx => "onnx",
        }
    }
}

impl fmt::Display for BackendKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BackendKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "native" => Ok(Self::Native),
            "onnx" => Ok(Self::Onnx),
            _ => Err(invalid("backend", s, "expected native, onnx or auto")),
        }
    }
}

/// Where a stage's warping and cost volume are computed (see [`EngineOptions::warp`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WarpPath {
    /// [`WarpPath::Graph`] on a GPU device (CUDA, TensorRT, Core ML), else [`WarpPath::Host`].
    #[default]
    Auto,
    /// The engine's Rust kernels on the CPU; the backend runs the network's parts.
    Host,
    /// The device path: every stage as the exported `stageN_volume` and `stageN_regularise`
    /// graphs on the ONNX backend's device, features and cost volumes kept in its memory (ONNX
    /// Runtime I/O binding); only the small tensors (homographies, hypotheses, depth and
    /// confidence) cross the bus.
    Graph,
}

impl WarpPath {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Host => "host",
            Self::Graph => "graph",
        }
    }
}

impl fmt::Display for WarpPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for WarpPath {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "host" => Ok(Self::Host),
            "graph" => Ok(Self::Graph),
            _ => Err(invalid("warp", s, "expected auto, host or graph")),
        }
    }
}

/// Options of the depth estimator. [`EngineOptions::validate`] checks them.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// Views per depth map, the reference included.
    pub views: usize,
    /// Base hypotheses spanning the depth range.
    pub numdepth: u32,
    /// Hypotheses per cascade stage.
    pub ndepths: [usize; 3],
    /// Interval ratios per stage (stage 1's is unused: it spans the whole range).
    pub ratios: [f32; 3],
    /// Factor on the cam files' depth interval (DTU evaluation 1.06).
    pub interval_scale: f64,
    pub resolution: Resolution,
    /// Threads for ONNX Runtime and the Rust side (0: one per core).
    pub threads: usize,
    /// Softmax temperature of the dynamic convolutions; must equal the graphs' (baked in at export).
    pub temperature: f64,
    /// The ONNX Runtime library; otherwise the system's library folders are searched (a program
    /// passes what [`crate::onnx::runtime::find_onnxruntime`] finds for where it is installed).
    pub ort_library: Option<PathBuf>,
    /// Which implementation computes the network (default: native where the CPU supports it).
    pub backend: BackendKind,
    /// Where the network runs (default: the CPU). Any other device runs the exported graphs
    /// through that device's ONNX Runtime execution provider; opening the engine fails with
    /// [`crate::Error::Device`] when the provider is missing, never falling back to the CPU.
    pub device: Device,
    /// Trade time for peak memory (`None`: when the network input exceeds [`LEAN_PIXELS`]):
    /// buffers are returned to the system after each stage instead of kept for the next view,
    /// one pair runs at a time, and glibc returns freed blocks of 1 MiB or more at once (see
    /// [`crate::onnx::runtime::release_large_frees`]). Pages are then faulted in again, which costs
    /// system time. The results are the same either way.
    pub lean_memory: Option<bool>,
    /// The instruction set of the native kernels (default: the best this CPU has); a level the
    /// CPU lacks is an error. Each engine runs at its own.
    pub cpu_level: crate::native::CpuLevel,
    /// Where the warping and cost volumes are computed (default: on the device for GPUs).
    pub warp: WarpPath,
    /// The precision of the native convolutions (default fp32); bf16 needs AVX512_BF16 and
    /// the native backend (see docs/precision.md).
    pub precision: crate::native::Precision,
    /// How the native kernels compute convolutions (default fast: Winograd in the layers where
    /// it meets the accuracy goal, docs/performance.md); no effect on the ONNX backend.
    pub conv: crate::native::ConvAlgorithm,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            views: 5,
            numdepth: 192,
            ndepths: [48, 32, 8],
            ratios: [4.0, 1.5, 0.75],
            interval_scale: 1.0,
            resolution: Resolution::MaxSize(1600),
            threads: 0,
            temperature: 0.01,
            ort_library: None,
            backend: BackendKind::Auto,
            device: Device::Cpu,
            lean_memory: None,
            cpu_level: crate::native::CpuLevel::Auto,
            warp: WarpPath::Auto,
            precision: crate::native::Precision::Fp32,
            conv: crate::native::ConvAlgorithm::Fast,
        }
    }
}

pub(crate) fn invalid(name: &'static str, value: impl ToString, msg: impl Into<String>) -> Error {
    Error::InvalidOption { name, value: value.to_string(), msg: msg.into() }
}

impl EngineOptions {
    /// Check every option; the error names the option, its value and what is accepted.
    pub fn validate(&self) -> Result<()> {
        let max_threads = crate::limits::thread_limit(crate::limits::available_cores());
        if self.threads > max_threads {
            return Err(invalid(
                "threads",
                self.threads,
                format!(
                    "at most {max_threads} on this machine (8 per core, at least 32); 0 uses one per core"
                ),
            ));
        }
        if self.views < 2 {
            return Err(invalid("views", self.views, "needs the reference and at least one source view"));
        }
        if self.numdepth < 2 {
            return Err(invalid("numdepth", self.numdepth, "needs at least 2 base hypotheses (default 192)"));
        }
        for (s, &d) in self.ndepths.iter().enumerate() {
            if d == 0 || d % 8 != 0 {
                return Err(invalid(
                    "ndepths",
                    format!("{:?}", self.ndepths),
                    format!("stage {} has {d} hypotheses; each stage needs a positive multiple of 8", s + 1),
                ));
            }
        }
        if self.ratios.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
            return Err(invalid("ratios", format!("{:?}", self.ratios), "interval ratios must be positive"));
        }
        if !(self.interval_scale.is_finite() && self.interval_scale > 0.0) {
            return Err(invalid("interval_scale", self.interval_scale, "must be a positive number"));
        }
        match self.resolution {
            Resolution::MaxSize(m) if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            Resolution::Exact(w, h) if w == 0 || h == 0 || w % 64 != 0 || h % 64 != 0 => {
                return Err(invalid(
                    "size",
                    format!("{w}x{h}"),
                    "both sides must be positive multiples of 64",
                ));
            }
            Resolution::Pad { max_size: Some(m) } if m < 64 => {
                return Err(invalid("max_size", m, "must be at least 64 pixels"));
            }
            _ => {}
        }
        if self.backend == BackendKind::Native && !self.device.is_cpu() {
            return Err(invalid(
                "backend",
                self.backend,
                format!(
                    "the native kernels run on the CPU only; drop --backend native to run on {}, \
                     or use --device cpu",
                    self.device
                ),
            ));
        }
        let isa = self.cpu_level.isa()?;
        if self.precision == crate::native::Precision::Bf16 {
            if self.backend == BackendKind::Onnx || self.warp == WarpPath::Graph || !self.device.is_cpu() {
                return Err(invalid(
                    "precision",
                    self.precision,
                    "bf16 runs on the native kernels only; use --backend native (or auto) on the CPU, \
                     or --precision fp32",
                ));
            }
            self.precision.bf16_for(isa)?;
        }
        // Like bf16, the direct convolutions are the native kernels' own: elsewhere the option
        // was accepted and ignored (and recorded in the store as if it had changed the numbers).
        if self.conv == crate::native::ConvAlgorithm::Direct
            && (self.backend == BackendKind::Onnx || self.warp == WarpPath::Graph || !self.device.is_cpu())
        {
            return Err(invalid(
                "conv",
                self.conv,
                "direct selects how the native kernels compute convolutions; ONNX Runtime computes \
                 its own. Use --backend native (or auto) on the CPU, or drop --conv",
            ));
        }
        // The same for the kernels' instruction set: ONNX Runtime picks its own.
        if self.cpu_level != crate::native::CpuLevel::Auto
            && super::resolved_backend(self) == BackendKind::Onnx
        {
            return Err(invalid(
                "cpu_level",
                self.cpu_level,
                "it selects the native kernels' instruction set, and these options run ONNX Runtime \
                 (which picks its own). Use --backend native on the CPU, or drop --cpu-level",
            ));
        }
        if self.warp == WarpPath::Graph && self.backend == BackendKind::Native {
            return Err(invalid(
                "warp",
                self.warp,
                "the device path runs the exported graphs through ONNX Runtime; use --backend onnx \
                 (or auto) with --warp graph, or --warp host with the native kernels",
            ));
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(invalid("temperature", self.temperature, "must be positive (default 0.01)"));
        }
        Ok(())
    }

    /// Whether the stages run as graphs on the device ([`WarpPath::Auto`] resolved: on the GPU
    /// providers).
    pub fn graph_warp(&self) -> bool {
        match self.warp {
            WarpPath::Graph => true,
            WarpPath::Host => false,
            WarpPath::Auto => matches!(self.device, Device::Cuda(_) | Device::TensorRt(_) | Device::CoreMl),
        }
    }

    /// Whether a problem of `pixels` network pixels runs lean (see [`EngineOptions::lean_memory`]).
    pub fn lean(&self, pixels: usize) -> bool {
        self.lean_memory.unwrap_or(pixels > LEAN_PIXELS)
    }

    /// Whether any problem at these options could run lean.
    pub(crate) fn may_run_lean(&self) -> bool {
        self.lean(max_pixels(self.resolution))
    }
}

/// Knobs for benchmarks and experiments, beyond [`EngineOptions`]: ONNX Runtime session settings
/// and the sizes the engine works in. The defaults are the measured best; results do not depend
/// on them. Pass them with [`crate::engine::Engine::with_tuning`].
#[derive(Debug, Clone, Copy)]
pub struct Tuning {
    /// Session settings (the thread count comes from [`EngineOptions::threads`]).
    pub session: SessionOptions,
    /// Largest `images x height x width` (half resolution) per call of the ONNX feature network's
    /// tail (0: all pairs' references, then all sources, in one call each). The feature network
    /// dominates the memory at large sizes; its cost per image barely depends on the batch.
    pub feature_pixels: usize,
    /// Largest slab of a cost volume held at once, in bytes: the first layer of each stage's
    /// 3D U-Net and the engine's part after the U-Net run over slabs of hypotheses of this size
    /// (one slab at small sizes), so the whole cost volume never is in memory.
    pub cost_slab_bytes: usize,
    /// Largest number of full-resolution pixels per call of the refinement network (it runs on
    /// bands of rows; one band at 640x512).
    pub refine_pixels: usize,
}

/// An upper bound of the network pixels of problems at `resolution`.
fn max_pixels(resolution: Resolution) -> usize {
    match resolution {
        Resolution::Exact(w, h) => w as usize * h as usize,
        Resolution::MaxSize(m) | Resolution::Pad { max_size: Some(m) } => m as usize * m as usize,
        Resolution::Pad { max_size: None } => usize::MAX,
    }
}

/// Network inputs above this many pixels run with [`EngineOptions::lean_memory`] by default
/// (640x512 is 0.33 M, the DTU evaluation's 1536x1152 1.77 M).
pub const LEAN_PIXELS: usize = 1 << 20;

/// Default [`Tuning::feature_pixels`]: one half-resolution image at 640x512 (smaller batches
/// measured faster as well as lighter: less memory traffic per call).
pub const DEFAULT_FEATURE_PIXELS: usize = 320 * 256;

impl Default for Tuning {
    fn default() -> Self {
        Self {
            session: SessionOptions::default(),
            feature_pixels: DEFAULT_FEATURE_PIXELS,
            cost_slab_bytes: 64 << 20,
            refine_pixels: 1 << 19,
        }
    }
}
