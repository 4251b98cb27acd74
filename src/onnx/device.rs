//! Where the towers run: ONNX Runtime's execution providers behind one `--device` flag.
//!
//! Every serving system a team would compare this with runs CLIP on a GPU. With `ort`'s
//! `load-dynamic` build the providers come with the library: the `onnxruntime-gpu` wheel's
//! `libonnxruntime.so` has CUDA and TensorRT, `onnxruntime-openvino`'s has OpenVINO, the plain
//! wheel only the CPU. A provider the library or the machine cannot run stops start-up with one
//! line that says which, what is missing and how to get it; the server never drops to the CPU
//! silently. A fallback is asked for by listing it: `--device cuda,cpu`.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Once;

use ort::ep::{self, ArbitrarilyConfigurableExecutionProvider, ExecutionProvider};
use ort::session::builder::SessionBuilder;

use crate::error::StartupError;

/// One execution provider and its device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Provider {
    /// ONNX Runtime's default CPU provider.
    Cpu,
    /// NVIDIA CUDA on GPU `device_id`.
    Cuda {
        /// The GPU's index.
        device_id: i32,
    },
    /// NVIDIA TensorRT on GPU `device_id` (nodes TensorRT cannot run fall back to CUDA/CPU).
    TensorRt {
        /// The GPU's index.
        device_id: i32,
    },
    /// Intel OpenVINO on `device_type` (`CPU`, `GPU`, `NPU`, ...).
    OpenVino {
        /// OpenVINO's device name.
        device_type: String,
    },
}

impl Provider {
    /// ONNX Runtime's name for the provider.
    pub fn ort_name(&self) -> &'static str {
        match self {
            Self::Cpu => "CPUExecutionProvider",
            Self::Cuda { .. } => "CUDAExecutionProvider",
            Self::TensorRt { .. } => "TensorrtExecutionProvider",
            Self::OpenVino { .. } => "OpenVINOExecutionProvider",
        }
    }

    /// Whether it runs on a GPU (bigger default batches pay off there).
    pub fn is_gpu(&self) -> bool {
        match self {
            Self::Cpu => false,
            Self::Cuda { .. } | Self::TensorRt { .. } => true,
            Self::OpenVino { device_type } => device_type.starts_with("GPU"),
        }
    }

    /// Where to get a library that has it.
    fn install_hint(&self) -> &'static str {
        match self {
            Self::Cpu => "",
            Self::Cuda { .. } | Self::TensorRt { .. } => {
                "install the onnxruntime-gpu wheel of the same version (pip install onnxruntime-gpu) \
                 with its CUDA and cuDNN libraries, and point --ort-lib or ORT_DYLIB_PATH at its \
                 libonnxruntime.so"
            }
            Self::OpenVino { .. } => {
                "install the onnxruntime-openvino wheel (pip install onnxruntime-openvino) and point \
                 --ort-lib or ORT_DYLIB_PATH at its libonnxruntime.so"
            }
        }
    }

    fn is_available(&self) -> bool {
        let available = match self {
            Self::Cpu => ep::CPU::is_available(),
            Self::Cuda { .. } => ep::CUDA::is_available(),
            Self::TensorRt { .. } => ep::TensorRT::is_available(),
            Self::OpenVino { .. } => ep::OpenVINO::is_available(),
        };
        available.unwrap_or(false)
    }

    fn register(
        &self,
        builder: SessionBuilder,
        options: &ProviderOptions,
        threads: usize,
    ) -> Result<SessionBuilder, Box<(SessionBuilder, String)>> {
        let dispatch = match self {
            Self::Cpu => return Ok(builder),
            Self::Cuda { device_id } => ep::CUDA::default().with_device_id(*device_id).build(),
            Self::TensorRt { device_id } => {
                let mut trt = ep::TensorRT::default()
                    .with_device_id(*device_id)
                    .with_fp16(options.trt_fp16);
                if let Some(dir) = &options.trt_engine_cache {
                    trt = trt
                        .with_engine_cache(true)
                        .with_engine_cache_path(dir.display())
                        .with_timing_cache(true)
                        .with_timing_cache_path(dir.display());
                }
                trt.build()
            }
            Self::OpenVino { device_type } => {
                // OpenVINO's own default is 8 threads, whatever the machine or --threads.
                let mut ov = ep::OpenVINO::default()
                    .with_device_type(device_type)
                    .with_num_threads(threads.max(1));
                match options.openvino_precision {
                    None => {}
                    // bf16 is not one of the provider's `precision` values: it is the OpenVINO
                    // runtime's inference precision hint, passed through its `load_config` JSON.
                    Some(OpenVinoPrecision::Bf16) => {
                        let config = serde_json::json!({
                            device_type.as_str(): { "INFERENCE_PRECISION_HINT": "bf16" }
                        });
                        ov = ov.with_arbitrary_config("load_config", config);
                    }
                    Some(precision) => ov = ov.with_precision(precision.ort_value()),
                }
                if let Some(dir) = &options.openvino_cache_dir {
                    ov = ov.with_cache_dir(dir.display());
                }
                ov.build()
            }
        };
        builder
            .with_execution_providers([dispatch.error_on_failure()])
            .map_err(|e| {
                let message = e.to_string();
                Box::new((e.recover(), message))
            })
    }
}

impl fmt::Display for Provider {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda { device_id } => write!(f, "cuda:{device_id}"),
            Self::TensorRt { device_id } => write!(f, "tensorrt:{device_id}"),
            Self::OpenVino { device_type } => write!(f, "openvino:{device_type}"),
        }
    }
}

/// The providers to try, in order: the first one that registers runs the towers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Device {
    /// At least one provider; `cpu`, if present, is last.
    pub chain: Vec<Provider>,
}

impl Default for Device {
    fn default() -> Self {
        Self {
            chain: vec![Provider::Cpu],
        }
    }
}

impl Device {
    /// Whether the first choice runs on a GPU.
    pub fn prefers_gpu(&self) -> bool {
        self.chain.first().is_some_and(Provider::is_gpu)
    }
}

const FORMS: &str =
    "cpu, cuda[:ID], tensorrt[:ID], openvino[:CPU|GPU|NPU], or a fallback list such as cuda,cpu";

impl FromStr for Device {
    type Err = String;

    fn from_str(spec: &str) -> Result<Self, String> {
        let mut chain = Vec::new();
        for part in spec.split(',').map(str::trim) {
            let (kind, arg) = match part.split_once(':') {
                Some((kind, arg)) => (kind, Some(arg)),
                None => (part, None),
            };
            let gpu = |arg: Option<&str>| -> Result<i32, String> {
                match arg {
                    None => Ok(0),
                    Some(id) => id
                        .parse::<i32>()
                        .ok()
                        .filter(|id| *id >= 0)
                        .ok_or_else(|| format!("device {part:?}: {id:?} is not a GPU index")),
                }
            };
            let provider = match kind.to_ascii_lowercase().as_str() {
                "cpu" if arg.is_none() => Provider::Cpu,
                "cuda" => Provider::Cuda {
                    device_id: gpu(arg)?,
                },
                "tensorrt" | "trt" => Provider::TensorRt {
                    device_id: gpu(arg)?,
                },
                "openvino" => Provider::OpenVino {
                    device_type: match arg {
                        None => "CPU".to_string(),
                        Some(t) if !t.is_empty() => t.to_ascii_uppercase(),
                        Some(_) => return Err(format!("device {part:?} names no OpenVINO device")),
                    },
                },
                _ => return Err(format!("unknown device {part:?}: use {FORMS}")),
            };
            if chain.contains(&Provider::Cpu) {
                return Err(format!(
                    "device {spec:?}: cpu can only come last (nothing after it is ever tried)"
                ));
            }
            if chain.contains(&provider) {
                return Err(format!("device {spec:?} lists {provider} twice"));
            }
            chain.push(provider);
        }
        Ok(Self { chain })
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<String> = self.chain.iter().map(ToString::to_string).collect();
        write!(f, "{}", names.join(","))
    }
}

/// Provider settings that matter for serving.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ProviderOptions {
    /// Where TensorRT keeps its built engines and timing cache, so restarts skip the build.
    pub trt_engine_cache: Option<PathBuf>,
    /// Let TensorRT run in fp16.
    pub trt_fp16: bool,
    /// OpenVINO's inference precision (its own default when `None`: f32 on a CPU).
    pub openvino_precision: Option<OpenVinoPrecision>,
    /// Where OpenVINO keeps its compiled models (one `.blob` per tower) so that restarts can skip
    /// compiling, where its libraries can read them back ([`prepare_cache_dir`] makes it ready).
    pub openvino_cache_dir: Option<PathBuf>,
}

/// Why the folder of `--openvino-cache-dir` cannot be used.
#[derive(Debug, thiserror::Error)]
pub(crate) enum CacheDirError {
    /// Something other than a folder is at the path.
    #[error("--openvino-cache-dir {}: not a folder", path.display())]
    NotAFolder {
        /// The path as given.
        path: PathBuf,
    },
    /// The folder does not exist and cannot be made.
    #[error("--openvino-cache-dir {}: cannot create the folder: {source}", path.display())]
    Create {
        /// The path as given.
        path: PathBuf,
        /// What the file system said.
        source: std::io::Error,
    },
    /// The folder exists but no file can be written in it.
    #[error("--openvino-cache-dir {}: cannot write in the folder: {source}", path.display())]
    NotWritable {
        /// The path as given.
        path: PathBuf,
        /// What the file system said.
        source: std::io::Error,
    },
}

/// Makes `dir` ready for OpenVINO's model cache: creates it (and its parents) when missing, and
/// checks that a file can be written there. OpenVINO itself would create a missing folder, but on
/// a path it cannot use (a file, a read-only folder) it fails the model's compilation with a
/// multi-line exception that names neither the flag nor the folder.
pub(crate) fn prepare_cache_dir(dir: &Path) -> Result<(), CacheDirError> {
    let path = || dir.to_path_buf();
    if std::fs::metadata(dir).is_ok_and(|m| !m.is_dir()) {
        return Err(CacheDirError::NotAFolder { path: path() });
    }
    std::fs::create_dir_all(dir).map_err(|source| CacheDirError::Create {
        path: path(),
        source,
    })?;
    // Another server sharing the folder may remove a probe of the same name (the same process
    // id in another container): that is no failure to write.
    let probe = dir.join(format!(".reward-server-write-check-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .and_then(|()| match std::fs::remove_file(&probe) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            removed => removed,
        })
        .map_err(|source| CacheDirError::NotWritable {
            path: path(),
            source,
        })
}

/// Whether the OpenVINO libraries this process loaded can read a cached CPU model back: OpenVINO's
/// CPU plugin rebuilds a cached model through the IR frontend (`libopenvino_ir_frontend.so`), which
/// the `onnxruntime-openvino` wheel does not ship; without it every load of a cached model fails,
/// and OpenVINO silently deletes the blob, compiles again and writes it anew. `None` where that
/// cannot be told (no `/proc/self/maps`, OpenVINO not loaded).
fn openvino_reads_cached_cpu_models() -> Option<bool> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    let lib = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .map(Path::new)
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libopenvino.so"))
        })?;
    let dir = std::fs::read_dir(lib.parent()?).ok()?;
    Some(dir.flatten().any(|entry| {
        entry
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with("libopenvino_ir_frontend.so"))
    }))
}

/// Said once per process: a cache folder on OpenVINO's CPU device whose libraries cannot read the
/// cached models back.
fn warn_if_cache_is_write_only(provider: &Provider, options: &ProviderOptions) {
    static ONCE: Once = Once::new();
    let on_cpu = matches!(provider, Provider::OpenVino { device_type } if device_type == "CPU");
    let Some(dir) = options.openvino_cache_dir.as_deref().filter(|_| on_cpu) else {
        return;
    };
    // Looked at once (both towers register the same provider with the same folder).
    ONCE.call_once(|| {
        if openvino_reads_cached_cpu_models() == Some(false) {
            tracing::warn!(
                cache_dir = %dir.display(),
                "--openvino-cache-dir saves no start-up time on openvino:CPU with these libraries: the loaded libopenvino.so has no IR frontend beside it (libopenvino_ir_frontend.so; the onnxruntime-openvino wheel ships none), which OpenVINO's CPU plugin needs to read a cached model back, so every start compiles the towers again and rewrites their blobs"
            );
        }
    });
}

/// The arithmetic OpenVINO runs the graphs in (the graphs themselves stay fp32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenVinoPrecision {
    /// float32 everywhere.
    Fp32,
    /// float16 (GPUs and NPUs).
    Fp16,
    /// bfloat16 matrix arithmetic (CPUs with AMX or AVX-512 BF16); about 2x fp32 on this
    /// project's Sapphire Rapids machine at the same zero-shot accuracy.
    Bf16,
    /// The model's own precision, no lowering at all.
    Accuracy,
}

impl OpenVinoPrecision {
    /// The value of the provider's `precision` option (bf16 has none; see [`Provider::OpenVino`]).
    fn ort_value(self) -> &'static str {
        match self {
            Self::Fp32 => "FP32",
            Self::Fp16 => "FP16",
            Self::Bf16 => "BF16",
            Self::Accuracy => "ACCURACY",
        }
    }
}

impl fmt::Display for OpenVinoPrecision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Fp32 => "fp32",
            Self::Fp16 => "fp16",
            Self::Bf16 => "bf16",
            Self::Accuracy => "accuracy",
        })
    }
}

impl FromStr for OpenVinoPrecision {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Self::Fp32),
            "fp16" | "f16" => Ok(Self::Fp16),
            "bf16" => Ok(Self::Bf16),
            "accuracy" => Ok(Self::Accuracy),
            _ => Err(format!(
                "unknown OpenVINO precision {s:?}: use fp32, fp16, bf16 or accuracy"
            )),
        }
    }
}

/// Whether this CPU has AMX bf16 (`amx_bf16` in `/proc/cpuinfo`'s flags), where OpenVINO's bf16
/// doubles throughput; `None` where that cannot be read (not Linux). Without it bf16 costs: with
/// plain AVX-512 OpenVINO emulates it (about 1/30 of fp32 where simulated).
pub fn cpu_has_amx_bf16() -> Option<bool> {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    Some(flags_have(&cpuinfo, "amx_bf16"))
}

/// Whether the first `flags` line of a `/proc/cpuinfo` text lists `flag`.
fn flags_have(cpuinfo: &str, flag: &str) -> bool {
    cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("flags")
                .map(|rest| rest.trim_start_matches([' ', '\t', ':']))
        })
        .is_some_and(|flags| flags.split_whitespace().any(|f| f == flag))
}

/// Registers the first provider of `device` that the library and machine can run; returns the
/// builder and the provider in use. A provider that fails is logged when another follows it,
/// and is the start-up error when it was the last. An OpenVINO cache folder is made ready first
/// when the chain has OpenVINO, and one that cannot be used stops start-up whatever follows.
pub(crate) fn apply(
    mut builder: SessionBuilder,
    device: &Device,
    options: &ProviderOptions,
    threads: usize,
) -> Result<(SessionBuilder, Provider), StartupError> {
    if let Some(dir) = &options.openvino_cache_dir
        && device
            .chain
            .iter()
            .any(|p| matches!(p, Provider::OpenVino { .. }))
    {
        prepare_cache_dir(dir).map_err(|e| StartupError::Runtime(e.to_string()))?;
    }
    let mut failures = Vec::new();
    for (i, provider) in device.chain.iter().enumerate() {
        let why = if !provider.is_available() {
            let have: Vec<&str> = [
                Provider::Cuda { device_id: 0 },
                Provider::TensorRt { device_id: 0 },
                Provider::OpenVino {
                    device_type: "CPU".into(),
                },
            ]
            .iter()
            .filter(|p| p.is_available())
            .map(Provider::ort_name)
            .collect();
            format!(
                "the ONNX Runtime library in use has no {} (it has CPUExecutionProvider{}{}): {}",
                provider.ort_name(),
                if have.is_empty() { "" } else { ", " },
                have.join(", "),
                provider.install_hint()
            )
        } else {
            match provider.register(builder, options, threads) {
                Ok(registered) => {
                    warn_if_cache_is_write_only(provider, options);
                    return Ok((registered, provider.clone()));
                }
                Err(failed) => {
                    let (recovered, message) = *failed;
                    builder = recovered;
                    // ONNX Runtime's messages may span lines (and end in a newline); the
                    // start-up error is one line.
                    let message = message.split_whitespace().collect::<Vec<_>>().join(" ");
                    format!(
                        "{} is in the library but could not start on this machine ({message}); check that the provider's libraries (libonnxruntime_providers_*.so and what they load) sit beside the ONNX Runtime library, the driver, and that the device exists",
                        provider.ort_name()
                    )
                }
            }
        };
        if i + 1 < device.chain.len() {
            tracing::warn!(provider = %provider, reason = %why, "execution provider unavailable; trying the next one of --device");
        }
        failures.push(format!("--device {provider}: {why}"));
    }
    Err(StartupError::Runtime(failures.join("; ")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_specs_parse_and_bad_ones_name_the_forms() {
        let parse = |s: &str| s.parse::<Device>();
        assert_eq!(parse("cpu").unwrap(), Device::default());
        assert_eq!(
            parse("cuda:1,cpu").unwrap().chain,
            [Provider::Cuda { device_id: 1 }, Provider::Cpu]
        );
        assert_eq!(parse("tensorrt").unwrap().to_string(), "tensorrt:0");
        assert_eq!(parse("openvino:gpu").unwrap().to_string(), "openvino:GPU");
        assert!(parse("cuda").unwrap().prefers_gpu());
        assert!(!parse("openvino").unwrap().prefers_gpu());
        assert!(parse("tpu").unwrap_err().contains("cuda[:ID]"));
        assert!(parse("cuda:x").unwrap_err().contains("not a GPU index"));
        assert!(parse("cpu,cuda").unwrap_err().contains("last"));
        assert!(parse("cuda,cuda:0").unwrap_err().contains("twice"));
    }

    #[test]
    fn amx_is_read_from_the_flags_line_only() {
        let sapphire = "processor\t: 0\nmodel name\t: Xeon amx_bf16\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n";
        assert!(flags_have(sapphire, "amx_bf16"));
        let ice_lake = "model name\t: amx_bf16 lookalike\nflags\t\t: fpu avx512f avx512_bf16x\n";
        assert!(!flags_have(ice_lake, "amx_bf16"));
        assert!(!flags_have(ice_lake, "avx512_bf16"));
        assert!(!flags_have("", "amx_bf16"));
    }

    #[test]
    fn a_cache_dir_is_created_and_a_file_or_a_path_below_one_is_refused() {
        let root = tempfile::tempdir().unwrap();
        let nested = root.path().join("a/b");
        prepare_cache_dir(&nested).unwrap();
        assert!(nested.is_dir());
        assert_eq!(
            std::fs::read_dir(&nested).unwrap().count(),
            0,
            "the write check leaves nothing"
        );
        prepare_cache_dir(&nested).expect("an existing folder is fine");

        let file = root.path().join("file");
        std::fs::write(&file, "x").unwrap();
        let error = prepare_cache_dir(&file).unwrap_err();
        assert!(matches!(error, CacheDirError::NotAFolder { .. }), "{error}");
        assert_eq!(
            error.to_string(),
            format!("--openvino-cache-dir {}: not a folder", file.display())
        );
        let below = file.join("cache");
        let error = prepare_cache_dir(&below).unwrap_err();
        assert!(matches!(error, CacheDirError::Create { .. }), "{error}");
        assert!(
            error.to_string().starts_with(&format!(
                "--openvino-cache-dir {}: cannot create the folder: ",
                below.display()
            )),
            "{error}"
        );

        // A read-only folder (only where permissions bind: not for root).
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let read_only = root.path().join("read-only");
            std::fs::create_dir(&read_only).unwrap();
            std::fs::set_permissions(&read_only, std::fs::Permissions::from_mode(0o555)).unwrap();
            if std::fs::write(read_only.join("probe"), "").is_err() {
                let error = prepare_cache_dir(&read_only).unwrap_err();
                assert!(
                    matches!(error, CacheDirError::NotWritable { .. }),
                    "{error}"
                );
            }
        }
    }

    #[test]
    fn openvino_precisions_parse_and_bad_ones_name_the_values() {
        let parse = |s: &str| s.parse::<OpenVinoPrecision>();
        assert_eq!(parse("BF16").unwrap(), OpenVinoPrecision::Bf16);
        assert_eq!(parse("f32").unwrap(), OpenVinoPrecision::Fp32);
        assert_eq!(parse("FP16").unwrap().ort_value(), "FP16");
        assert_eq!(parse("Accuracy").unwrap().to_string(), "accuracy");
        assert!(
            parse("int8")
                .unwrap_err()
                .contains("fp32, fp16, bf16 or accuracy")
        );
    }
}
