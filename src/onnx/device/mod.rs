//! Where the towers run: ONNX Runtime's execution providers behind one `--device` flag.
//!
//! Every serving system a team would compare this with runs CLIP on a GPU. With `ort`'s
//! `load-dynamic` build the providers come with the library: the `onnxruntime-gpu` wheel's
//! `libonnxruntime.so` has CUDA and TensorRT, `onnxruntime-openvino`'s has OpenVINO, the plain
//! wheel only the CPU. A provider the library or the machine cannot run stops start-up with one
//! line that says which, what is missing and how to get it; the server never drops to the CPU
//! silently. A fallback is asked for by listing it: `--device cuda,cpu`. `--device auto` (the
//! default, [`DeviceRequest`]) picks the fastest path the library and the machine have.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use ort::ep::{self, ArbitrarilyConfigurableExecutionProvider, ExecutionProvider};
use ort::session::builder::SessionBuilder;

use crate::error::StartupError;

mod auto;
mod openvino;

pub use auto::DeviceRequest;
pub(crate) use auto::{Machine, choose, library_venvs};
pub use openvino::{CpuBf16, OpenVinoPrecision, cpu_bf16};
use openvino::{prepare_cache_dir, warn_if_cache_is_write_only};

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
    /// compiling, where its libraries can read them back (`prepare_cache_dir` makes it ready).
    pub openvino_cache_dir: Option<PathBuf>,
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
}
