//! Where ONNX Runtime runs the graphs: [`Device`] names an execution provider and its device,
//! [`Device::parse_list`] reads the command line's `--device` (a list deals reference views over
//! several devices, one engine each), and [`execution_provider`] registers the provider on a
//! session so that failure is an [`Error::Device`] saying what is missing and the command that
//! installs it, never a silent fallback to the CPU.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::ep::ExecutionProvider;
use ort::session::builder::SessionBuilder;

use crate::error::{Error, Result};

/// A device the network runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Device {
    /// The CPU: the engine's own kernels where the CPU has AVX-512 or AVX2+FMA, else ONNX Runtime (see
    /// [`crate::engine::BackendKind::Auto`]).
    #[default]
    Cpu,
    /// An NVIDIA GPU through ONNX Runtime's CUDA provider (`onnxruntime-gpu`), by CUDA index.
    Cuda(u32),
    /// An NVIDIA GPU through ONNX Runtime's TensorRT provider (`onnxruntime-gpu` and TensorRT).
    TensorRt(u32),
    /// OpenVINO's CPU runtime through its ONNX Runtime plugin (`onnxruntime-ep-openvino`).
    OpenVino,
    /// Apple's Core ML (ONNX Runtime's macOS build).
    CoreMl,
}

/// The command that installs ONNX Runtime's GPU build into the project's virtualenv.
pub const GPU_FIX: &str = "`make gpu-runtime` in the cdsmvs folder (that is: .venv/bin/pip uninstall -y \
onnxruntime && .venv/bin/pip install 'onnxruntime-gpu[cuda,cudnn]==1.31.1'), or pass --ort-library \
with the GPU build's libonnxruntime.so.1.31.1";

/// The command that installs OpenVINO's plugin for ONNX Runtime.
pub const OPENVINO_FIX: &str = "`make openvino-runtime` in the cdsmvs folder (that is: .venv/bin/pip \
install onnxruntime-ep-openvino==1.8.1, beside onnxruntime==1.31.1)";

/// File name of OpenVINO's plugin execution provider.
const OPENVINO_PLUGIN: &str = if cfg!(windows) {
    "onnxruntime_providers_openvino_plugin.dll"
} else {
    "libonnxruntime_providers_openvino_plugin.so"
};

impl Device {
    /// The name on the command line (`cpu`, `cuda:0`, `tensorrt:1`, `openvino`, `coreml`).
    pub fn name(self) -> String {
        match self {
            Self::Cpu => "cpu".into(),
            Self::Cuda(i) => format!("cuda:{i}"),
            Self::TensorRt(i) => format!("tensorrt:{i}"),
            Self::OpenVino => "openvino".into(),
            Self::CoreMl => "coreml".into(),
        }
    }

    /// Whether this is the plain CPU (the native kernels may run).
    pub fn is_cpu(self) -> bool {
        self == Self::Cpu
    }

    /// A comma-separated list of devices: `cpu`, `cuda`, `cuda:1`, `cuda:0,1` (indices after the
    /// first inherit its kind), `cuda:0,tensorrt:1`, `openvino`, `coreml`. Each device is listed
    /// once.
    pub fn parse_list(text: &str) -> Result<Vec<Device>> {
        let bad = |msg: String| Error::InvalidOption { name: "device", value: text.to_string(), msg };
        let mut out: Vec<Device> = Vec::new();
        for item in text.split(',').map(str::trim) {
            if item.is_empty() {
                return Err(bad("an empty entry in the list".into()));
            }
            let dev = if item.bytes().all(|b| b.is_ascii_digit()) {
                let index = parse_index(item).map_err(&bad)?;
                match out.last() {
                    Some(Device::Cuda(_)) => Device::Cuda(index),
                    Some(Device::TensorRt(_)) => Device::TensorRt(index),
                    _ => {
                        return Err(bad(format!(
                            "{item:?} is a bare index; it must follow cuda:N or tensorrt:N (e.g. cuda:0,1)"
                        )))
                    }
                }
            } else {
                item.parse::<Device>().map_err(|e| match e {
                    Error::InvalidOption { msg, .. } => bad(msg),
                    other => other,
                })?
            };
            if out.contains(&dev) {
                return Err(bad(format!("{} is listed twice", dev.name())));
            }
            out.push(dev);
        }
        if out.len() > 1 && out.iter().any(|d| !matches!(d, Device::Cuda(_) | Device::TensorRt(_))) {
            return Err(bad("only GPUs (cuda:N, tensorrt:N) can be listed together".into()));
        }
        Ok(out)
    }

    /// The ONNX Runtime provider this device needs (`None`: the CPU's, always there).
    pub fn provider_name(self) -> Option<&'static str> {
        match self {
            Self::Cpu => None,
            Self::Cuda(_) => Some(ort::ep::CUDA::NAME),
            Self::TensorRt(_) => Some(ort::ep::TensorRT::NAME),
            Self::OpenVino => Some(ort::ep::OpenVINO::NAME),
            Self::CoreMl => Some(ort::ep::CoreML::NAME),
        }
    }
}

fn parse_index(s: &str) -> std::result::Result<u32, String> {
    s.parse::<u32>().map_err(|_| format!("{s:?} is not a device index (0, 1, ...)"))
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for Device {
    type Err = Error;
    /// One device (see [`Device::parse_list`] for lists).
    fn from_str(s: &str) -> Result<Self> {
        let bad = |msg: String| Error::InvalidOption { name: "device", value: s.to_string(), msg };
        let lower = s.trim().to_ascii_lowercase();
        let (kind, index) = match lower.split_once(':') {
            Some((k, i)) => (k, Some(parse_index(i.trim()).map_err(bad)?)),
            None => (lower.as_str(), None),
        };
        let no_index = |d: Device| match index {
            None => Ok(d),
            Some(_) => Err(bad(format!("{kind} takes no device index"))),
        };
        match kind.trim() {
            "cpu" => no_index(Device::Cpu),
            "cuda" | "gpu" => Ok(Device::Cuda(index.unwrap_or(0))),
            "tensorrt" | "trt" => Ok(Device::TensorRt(index.unwrap_or(0))),
            "openvino" => no_index(Device::OpenVino),
            "coreml" => no_index(Device::CoreMl),
            other => Err(bad(format!(
                "unknown device {other:?}; expected cpu, cuda[:N], tensorrt[:N], openvino or coreml"
            ))),
        }
    }
}

fn device_err(device: Device, msg: impl Into<String>) -> Error {
    Error::Device { device: device.name(), msg: msg.into() }
}

/// The providers the loaded ONNX Runtime library was built with.
pub fn available_providers() -> Result<Vec<String>> {
    let api = ort::api();
    let mut names: *mut *mut std::ffi::c_char = std::ptr::null_mut();
    let mut n: std::ffi::c_int = 0;
    // SAFETY: ONNX Runtime is loaded (the caller holds its environment); the array it returns is
    // read, copied and released here.
    unsafe {
        let status = (api.GetAvailableProviders)(&mut names, &mut n);
        if !status.0.is_null() {
            (api.ReleaseStatus)(status.0);
            return Err(Error::Runtime("could not list the execution providers".into()));
        }
        if names.is_null() {
            return Ok(Vec::new());
        }
        let out = (0..usize::try_from(n).unwrap_or(0))
            .map(|i| std::ffi::CStr::from_ptr(*names.add(i)).to_string_lossy().into_owned())
            .collect();
        let _ = (api.ReleaseAvailableProviders)(names, n);
        Ok(out)
    }
}

/// `Ok` when the loaded library has `device`'s provider built in; otherwise the error that names
/// the library, what it has, and what to install.
fn require_builtin(device: Device, library: Option<&Path>) -> Result<()> {
    let Some(name) = device.provider_name() else { return Ok(()) };
    let have = available_providers()?;
    if have.iter().any(|p| p == name) {
        return Ok(());
    }
    let lib = library.map_or_else(|| "the loaded ONNX Runtime".to_string(), |p| p.display().to_string());
    let fix = match device {
        Device::Cuda(_) => format!("install ONNX Runtime's GPU build: {GPU_FIX}"),
        Device::TensorRt(_) => format!(
            "install ONNX Runtime's GPU build ({GPU_FIX}) and TensorRT's libraries \
             (.venv/bin/pip install tensorrt-cu13); see the README's table of devices"
        ),
        Device::CoreMl => "Core ML is in ONNX Runtime's macOS build only: on a Mac, \
                           .venv/bin/pip install onnxruntime==1.31.1"
            .into(),
        Device::OpenVino => format!("install OpenVINO's plugin: {OPENVINO_FIX}"),
        Device::Cpu => String::new(),
    };
    Err(device_err(device, format!("{lib} has no {name} (it has {}); {fix}", have.join(", "))))
}

/// Shared libraries of the CUDA and cuDNN pip wheels (`site-packages/nvidia/*/lib`) that the CUDA
/// provider loads, in dependency order.
const CUDA_LIBS: &[&str] = &[
    "libcudart.so",
    "libnvJitLink.so",
    "libcublasLt.so",
    "libcublas.so",
    "libcufft.so",
    "libcurand.so",
    "libnvrtc.so",
    "libcudnn.so",
    "libcudnn_graph.so",
    "libcudnn_ops.so",
    "libcudnn_heuristic.so",
    "libcudnn_adv.so",
    "libcudnn_cnn.so",
    "libcudnn_engines_precompiled.so",
    "libcudnn_engines_runtime_compiled.so",
];

/// The `site-packages` folder of a library inside a pip wheel (`.../site-packages/onnxruntime/capi/lib`).
fn site_packages(library: &Path) -> Option<PathBuf> {
    library.ancestors().find(|a| a.file_name().is_some_and(|n| n == "site-packages")).map(Path::to_path_buf)
}

/// Preload the CUDA and cuDNN libraries of the `nvidia-*` wheels installed beside the ONNX Runtime
/// library, so the CUDA provider finds them without `LD_LIBRARY_PATH`. Returns how many were
/// loaded (none when the wheels are absent: then the system's libraries are used).
fn preload_cuda_wheels(library: Option<&Path>) -> usize {
    static LOADED: OnceLock<usize> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let Some(nvidia) = library.and_then(site_packages).map(|s| s.join("nvidia")) else { return 0 };
        let mut files: Vec<PathBuf> = Vec::new();
        for entry in std::fs::read_dir(&nvidia).into_iter().flatten().flatten() {
            for lib in std::fs::read_dir(entry.path().join("lib")).into_iter().flatten().flatten() {
                files.push(lib.path());
            }
        }
        let mut loaded = 0;
        for stem in CUDA_LIBS {
            // The versioned name (`libcudart.so.13`), the highest version first.
            let mut matches: Vec<&PathBuf> = files
                .iter()
                .filter(|p| {
                    p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                        n.strip_prefix(stem).is_some_and(|rest| rest.starts_with('.') || rest.is_empty())
                    })
                })
                .collect();
            matches.sort();
            if let Some(p) = matches.last() {
                match ort::util::preload_dylib(p.as_path()) {
                    Ok(()) => loaded += 1,
                    Err(e) => tracing::warn!(library = %p.display(), "could not preload: {e}"),
                }
            }
        }
        tracing::debug!(folder = %nvidia.display(), loaded, "CUDA wheels preloaded");
        loaded
    })
}

/// Where OpenVINO's plugin is: beside the ONNX Runtime wheel (`site-packages/onnxruntime_ep_openvino`),
/// else in the project's virtualenvs.
fn find_openvino_plugin(library: Option<&Path>) -> Option<PathBuf> {
    let mut roots: Vec<PathBuf> = library.and_then(site_packages).into_iter().collect();
    for venv in crate::onnx::locate::venv_candidates() {
        let lib = venv.join("lib");
        for py in std::fs::read_dir(&lib).into_iter().flatten().flatten() {
            roots.push(py.path().join("site-packages"));
        }
    }
    roots.into_iter().map(|s| s.join("onnxruntime_ep_openvino").join(OPENVINO_PLUGIN)).find(|p| p.is_file())
}

/// Register OpenVINO's plugin with the environment once per process; the error says what to install.
fn register_openvino(env: &Environment, library: Option<&Path>) -> Result<()> {
    static REGISTERED: OnceLock<std::result::Result<PathBuf, String>> = OnceLock::new();
    let res = REGISTERED.get_or_init(|| {
        let plugin = find_openvino_plugin(library).ok_or_else(|| {
            format!(
                "OpenVINO's plugin for ONNX Runtime ({OPENVINO_PLUGIN}) is not installed beside {}; \
                 {OPENVINO_FIX}",
                library.map_or_else(|| "ONNX Runtime".to_string(), |p| p.display().to_string())
            )
        })?;
        env.register_ep_library("OpenVINO", &plugin).map_err(|e| {
            format!("could not load OpenVINO's plugin {}: {e}; {OPENVINO_FIX}", plugin.display())
        })?;
        tracing::debug!(plugin = %plugin.display(), "OpenVINO registered");
        Ok(plugin)
    });
    res.as_ref().map(|_| ()).map_err(|msg| device_err(Device::OpenVino, msg.clone()))
}

/// Whether OpenVINO's plugin can be registered (it is installed and loads).
pub fn openvino_available(env: &Environment, library: Option<&Path>) -> bool {
    register_openvino(env, library).is_ok()
}

/// The PCI vendor name of the devices OpenVINO's plugin offers: its device discovery skips every
/// device whose vendor is not Intel (0x8086), whatever OpenVINO itself could run on.
pub const OPENVINO_VENDOR: &str = "Intel";

/// Whether OpenVINO's plugin (registered) offers this host's CPU. `Err` says why not: the plugin
/// is missing, or it offers only Intel devices and this CPU is another vendor's.
pub fn openvino_cpu(env: &Environment, library: Option<&Path>) -> Result<()> {
    register_openvino(env, library)?;
    let offered = env.devices().any(|d| {
        d.ep().is_ok_and(|n| n == ort::ep::OpenVINO::NAME)
            && d.hardware_device().ty() == ort::memory::DeviceType::CPU
    });
    if offered {
        Ok(())
    } else {
        Err(device_err(Device::OpenVino, openvino_no_device(env)))
    }
}

/// Why the registered plugin offers no CPU device, naming the CPU's vendor as ONNX Runtime sees it.
fn openvino_no_device(env: &Environment) -> String {
    let vendor = env
        .devices()
        .map(|d| d.hardware_device())
        .find(|h| h.ty() == ort::memory::DeviceType::CPU)
        .and_then(|h| h.vendor().ok().map(str::to_string))
        .unwrap_or_else(|| "unknown".to_string());
    if vendor != OPENVINO_VENDOR {
        format!(
            "OpenVINO's ONNX Runtime plugin offers only {OPENVINO_VENDOR} devices, and this CPU's vendor is \
             {vendor}, so --device openvino cannot run on it; use --device cpu (the engine's own kernels, or \
             ONNX Runtime's CPU provider with --backend onnx)"
        )
    } else {
        format!(
            "OpenVINO's plugin is loaded but offers no CPU device on this {vendor} CPU; check that OpenVINO \
             supports it (x86-64 with SSE4.2 or ARM64), or use --device cpu"
        )
    }
}

/// OpenVINO settings: full precision (on CPUs with AMX or AVX-512 BF16 it would otherwise compute
/// in bfloat16) and the session's thread count.
fn openvino_config(threads: usize) -> String {
    format!(r#"{{"CPU": {{"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": "{threads}"}}}}"#)
}

/// Register `device`'s execution provider on `builder` (the CPU provider stays as the fallback for
/// operators the device lacks). `library` is the loaded ONNX Runtime library, for the messages and
/// to find the wheels installed beside it.
pub fn execution_provider(
    builder: SessionBuilder,
    env: &Environment,
    device: Device,
    threads: usize,
    library: Option<&Path>,
) -> Result<SessionBuilder> {
    let fail = |e: ort::Error| {
        let fix = match device {
            Device::Cuda(_) | Device::TensorRt(_) => {
                "check that the GPU exists (nvidia-smi), its driver is recent enough for CUDA 13, and \
                 the CUDA and cuDNN libraries are installed (they come with `make gpu-runtime`)"
            }
            _ => "see the README's table of devices",
        };
        device_err(device, format!("could not start {}: {e}; {fix}", device.provider_name().unwrap_or("CPU")))
    };
    let with = |b: SessionBuilder, ep: ort::ep::ExecutionProviderDispatch| {
        b.with_execution_providers([ep.error_on_failure()]).map_err(|e| fail(e.into()))
    };
    match device {
        Device::Cpu => Ok(builder),
        Device::Cuda(id) => {
            require_builtin(device, library)?;
            preload_cuda_wheels(library);
            with(builder, cuda(gpu_index(device, id)?))
        }
        Device::TensorRt(id) => {
            require_builtin(device, library)?;
            preload_cuda_wheels(library);
            let id = gpu_index(device, id)?;
            // TensorRT's engines for the shapes seen, then CUDA for what TensorRT does not take.
            let b = with(builder, ort::ep::TensorRT::default().with_device_id(id).build())?;
            with(b, cuda(id))
        }
        Device::CoreMl => {
            require_builtin(device, library)?;
            with(builder, ort::ep::CoreML::default().build())
        }
        Device::OpenVino => {
            register_openvino(env, library)?;
            let devices: Vec<_> = env
                .devices()
                .filter(|d| {
                    d.ep().is_ok_and(|n| n == ort::ep::OpenVINO::NAME)
                        && d.hardware_device().ty() == ort::memory::DeviceType::CPU
                })
                .collect();
            if devices.is_empty() {
                return Err(device_err(device, openvino_no_device(env)));
            }
            let options =
                [(format!("{}.load_config", ort::ep::OpenVINO::NAME), openvino_config(threads.max(1)))];
            builder.with_devices(devices, Some(&options)).map_err(|e| fail(e.into()))
        }
    }
}

/// The CUDA provider on GPU `id`, in full f32 (no TF32 convolutions: the results must meet the
/// same tolerances as on the CPU).
fn cuda(id: i32) -> ort::ep::ExecutionProviderDispatch {
    ort::ep::CUDA::default().with_device_id(id).with_tf32(false).build()
}

fn gpu_index(device: Device, id: u32) -> Result<i32> {
    i32::try_from(id).map_err(|_| device_err(device, "the device index is too large"))
}
