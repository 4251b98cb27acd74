//! `--device auto`, the default: the fastest path that the ONNX Runtime library and the machine
//! have, chosen at start-up, with the reason logged and reported by `Info`.
//!
//! The rule, in order (measured figures: docs/execution-providers.md):
//! 1. CUDA, when the library has it (the `onnxruntime-gpu` wheel) and an NVIDIA GPU is present,
//!    with the CPU provider after it should CUDA fail to start. TensorRT only when asked.
//! 2. OpenVINO on the CPU, when the library has it (the `onnxruntime-openvino` wheel) and the CPU
//!    is x86-64: in bf16 where the CPU has hardware bf16 (AMX or AVX-512 BF16), else in fp32.
//!    OpenVINO's fp32 measured faster than the CPU provider on every CPU tried.
//! 3. Otherwise the CPU provider.
//!
//! Every path but the CPU provider itself then checks its own output against the CPU provider's
//! at start ([`crate::onnx::fidelity`]); auto falls back to the CPU provider in fp32 where that
//! check fails. The library is found as before, but auto looks first in `.venv-gpu` (when an
//! NVIDIA GPU is present) and `.venv-openvino` (on x86-64) beside `.venv`
//! ([`library_venvs`]).

use std::fmt;
use std::str::FromStr;

use super::{CpuBf16, Device, OpenVinoPrecision, Provider};

/// What `--device` asks for: `auto`, or a provider list.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum DeviceRequest {
    /// The fastest path the library and the machine have.
    #[default]
    Auto,
    /// These providers, in this order (an explicit choice always wins).
    Chain(Device),
}

impl FromStr for DeviceRequest {
    type Err = String;

    fn from_str(spec: &str) -> Result<Self, String> {
        if spec.trim().eq_ignore_ascii_case("auto") {
            return Ok(Self::Auto);
        }
        spec.parse().map(Self::Chain).map_err(|e| {
            if spec
                .split(',')
                .any(|p| p.trim().eq_ignore_ascii_case("auto"))
            {
                format!("device {spec:?}: auto stands alone (it picks its own fallback)")
            } else {
                format!("{e} (or auto)")
            }
        })
    }
}

impl fmt::Display for DeviceRequest {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Chain(device) => device.fmt(f),
        }
    }
}

/// What auto looks at: the library's providers and the machine.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Machine {
    /// The loaded library has CUDAExecutionProvider.
    pub(crate) library_has_cuda: bool,
    /// The loaded library has OpenVINOExecutionProvider.
    pub(crate) library_has_openvino: bool,
    /// An NVIDIA GPU and its driver are present.
    pub(crate) nvidia_gpu: bool,
    /// The CPU is x86-64 (OpenVINO's CPU plugin).
    pub(crate) x86_64: bool,
    /// The CPU's hardware bf16, where known.
    pub(crate) bf16: Option<CpuBf16>,
}

impl Machine {
    /// This machine, with the library already loaded.
    pub(crate) fn probe() -> Self {
        Self {
            library_has_cuda: (Provider::Cuda { device_id: 0 }).is_available(),
            library_has_openvino: (Provider::OpenVino {
                device_type: "CPU".into(),
            })
            .is_available(),
            nvidia_gpu: nvidia_gpu_present(),
            x86_64: cfg!(target_arch = "x86_64"),
            bf16: super::cpu_bf16(),
        }
    }
}

/// What auto chose, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct AutoChoice {
    /// The providers to try.
    pub(crate) device: Device,
    /// OpenVINO's precision, when OpenVINO was chosen.
    pub(crate) openvino_precision: Option<OpenVinoPrecision>,
    /// One sentence for the start log and `Info`.
    pub(crate) reason: String,
}

/// The rule of the module doc, applied to `machine`.
pub(crate) fn choose(machine: &Machine) -> AutoChoice {
    if machine.library_has_cuda && machine.nvidia_gpu {
        return AutoChoice {
            device: Device {
                chain: vec![Provider::Cuda { device_id: 0 }, Provider::Cpu],
            },
            openvino_precision: None,
            reason: "auto: the ONNX Runtime library has CUDA and an NVIDIA GPU is present: cuda:0 (the CPU provider if it cannot start)".into(),
        };
    }
    if machine.library_has_openvino && machine.x86_64 {
        let (precision, why) = match machine.bf16 {
            Some(bf16 @ (CpuBf16::Amx | CpuBf16::Avx512)) => {
                (OpenVinoPrecision::Bf16, format!("the CPU has {bf16}"))
            }
            Some(CpuBf16::None) => (
                OpenVinoPrecision::Fp32,
                "the CPU has no hardware bf16".into(),
            ),
            None => (
                OpenVinoPrecision::Fp32,
                "the CPU's bf16 support is unknown".into(),
            ),
        };
        return AutoChoice {
            device: Device {
                chain: vec![
                    Provider::OpenVino {
                        device_type: "CPU".into(),
                    },
                    Provider::Cpu,
                ],
            },
            openvino_precision: Some(precision),
            reason: format!(
                "auto: the ONNX Runtime library has OpenVINO and {why}: openvino:CPU in {precision}"
            ),
        };
    }
    let missing = if machine.library_has_cuda {
        "the library has CUDA but no NVIDIA GPU is present"
    } else if machine.library_has_openvino {
        "the library has OpenVINO but the CPU is not x86-64"
    } else {
        "the ONNX Runtime library has only the CPU provider"
    };
    AutoChoice {
        device: Device::default(),
        openvino_precision: None,
        reason: format!("auto: {missing}: cpu"),
    }
}

/// Whether an NVIDIA GPU and its driver are present (the driver's `/proc` entries, or a device
/// node).
pub(crate) fn nvidia_gpu_present() -> bool {
    std::fs::read_dir("/proc/driver/nvidia/gpus").is_ok_and(|mut gpus| gpus.next().is_some())
        || std::path::Path::new("/dev/nvidia0").exists()
}

/// The virtualenvs auto looks for the library in, in order: `.venv-gpu` when an NVIDIA GPU is
/// present, `.venv-openvino` on x86-64, then `.venv`.
pub(crate) fn library_venvs() -> Vec<&'static str> {
    let mut venvs = Vec::new();
    if nvidia_gpu_present() {
        venvs.push(".venv-gpu");
    }
    if cfg!(target_arch = "x86_64") {
        venvs.push(".venv-openvino");
    }
    venvs.push(".venv");
    venvs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn machine() -> Machine {
        Machine {
            library_has_cuda: false,
            library_has_openvino: false,
            nvidia_gpu: false,
            x86_64: true,
            bf16: Some(CpuBf16::None),
        }
    }

    #[test]
    fn auto_parses_alone_and_explicit_chains_still_parse() {
        assert_eq!("auto".parse::<DeviceRequest>(), Ok(DeviceRequest::Auto));
        assert_eq!("AUTO".parse::<DeviceRequest>(), Ok(DeviceRequest::Auto));
        assert_eq!(
            "cuda,cpu".parse::<DeviceRequest>().unwrap().to_string(),
            "cuda:0,cpu"
        );
        assert!(
            "auto,cpu"
                .parse::<DeviceRequest>()
                .unwrap_err()
                .contains("stands alone")
        );
        assert!(
            "tpu"
                .parse::<DeviceRequest>()
                .unwrap_err()
                .contains("or auto")
        );
        assert_eq!(DeviceRequest::default().to_string(), "auto");
    }

    #[test]
    fn a_gpu_library_on_a_gpu_machine_picks_cuda_with_the_cpu_after_it() {
        let choice = choose(&Machine {
            library_has_cuda: true,
            nvidia_gpu: true,
            ..machine()
        });
        assert_eq!(choice.device.to_string(), "cuda:0,cpu");
        assert!(choice.reason.contains("NVIDIA GPU"), "{}", choice.reason);
    }

    #[test]
    fn a_gpu_library_without_a_gpu_runs_on_the_cpu_and_says_why() {
        let choice = choose(&Machine {
            library_has_cuda: true,
            ..machine()
        });
        assert_eq!(choice.device, Device::default());
        assert!(choice.reason.contains("no NVIDIA GPU"), "{}", choice.reason);
    }

    #[test]
    fn openvino_runs_in_bf16_only_where_the_cpu_has_it_in_hardware() {
        for (bf16, precision) in [
            (Some(CpuBf16::Amx), OpenVinoPrecision::Bf16),
            (Some(CpuBf16::Avx512), OpenVinoPrecision::Bf16),
            (Some(CpuBf16::None), OpenVinoPrecision::Fp32),
            (None, OpenVinoPrecision::Fp32),
        ] {
            let choice = choose(&Machine {
                library_has_openvino: true,
                bf16,
                ..machine()
            });
            assert_eq!(choice.device.to_string(), "openvino:CPU,cpu");
            assert_eq!(choice.openvino_precision, Some(precision), "{bf16:?}");
            assert!(
                choice.reason.contains(&precision.to_string()),
                "{}",
                choice.reason
            );
        }
    }

    #[test]
    fn openvino_is_not_chosen_off_x86_and_the_plain_library_runs_the_cpu_provider() {
        let arm = choose(&Machine {
            library_has_openvino: true,
            x86_64: false,
            ..machine()
        });
        assert_eq!(arm.device, Device::default());
        let plain = choose(&machine());
        assert_eq!(plain.device, Device::default());
        assert!(
            plain.reason.contains("only the CPU provider"),
            "{}",
            plain.reason
        );
    }

    #[test]
    fn the_library_search_ends_with_the_plain_virtualenv() {
        assert_eq!(library_venvs().last(), Some(&".venv"));
    }
}
