//! ONNX Runtime I/O binding for the vision tower (`--io-binding`).
//!
//! Why: on CUDA and TensorRT, `Session::run` on ordinary (pageable) host memory makes the driver
//! stage the whole batch through its own page-locked buffer and copy it synchronously, and
//! stage the embeddings the same way back; a batch of 64 ViT-B/32 images is 38.5 MB. Bound, each
//! batch's pixels are written once, straight into page-locked memory from ONNX Runtime's
//! `CudaPinned` allocator, which the GPU reads by DMA, and the embeddings come back into
//! page-locked memory too. On the CPU provider (and OpenVINO on the CPU) the session already
//! reads the batch in place, so binding saves nothing there: `auto` binds only on CUDA and
//! TensorRT, and `on` binds anywhere so the two paths can be compared
//! (`reward-bench --compare-io-binding`). The text tower is not bound: its inputs are a few
//! hundred token ids.
//!
//! Bounds: one batch's input stays allocated between the copy and the end of its run (the
//! binding lets go of it after every run), from the provider's arena, as in the plain path.

use std::fmt;
use std::str::FromStr;

use ort::memory::{AllocationDevice, Allocator, AllocatorType, MemoryInfo, MemoryType};
use ort::session::{IoBinding, Session};
use ort::value::Tensor;

use crate::onnx::device::Provider;

/// Whether the vision tower binds its input and output (`--io-binding`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum IoBindingMode {
    /// Bind on CUDA and TensorRT, where page-locked memory saves a staging copy each way.
    #[default]
    Auto,
    /// Bind on every provider (on the CPU it only measures the path; it saves nothing there).
    On,
    /// Never bind: plain `Session::run`.
    Off,
}

impl IoBindingMode {
    /// Whether a session on `provider` binds.
    pub fn binds(self, provider: &Provider) -> bool {
        match self {
            Self::Auto => host_memory(provider) == HostMemory::PageLocked,
            Self::On => true,
            Self::Off => false,
        }
    }
}

impl fmt::Display for IoBindingMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::On => "on",
            Self::Off => "off",
        })
    }
}

impl FromStr for IoBindingMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "on" | "true" => Ok(Self::On),
            "off" | "false" => Ok(Self::Off),
            _ => Err(format!(
                "unknown I/O binding mode {s:?}: use auto, on or off"
            )),
        }
    }
}

/// Where a bound session's host-side buffers live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostMemory {
    /// Page-locked memory from the CUDA provider's `CudaPinned` allocator (CUDA, TensorRT).
    PageLocked,
    /// Ordinary memory from ONNX Runtime's CPU allocator (every other provider).
    Ordinary,
}

impl fmt::Display for HostMemory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::PageLocked => "page-locked",
            Self::Ordinary => "ordinary",
        })
    }
}

/// The host memory a bound session on `provider` uses.
pub(crate) fn host_memory(provider: &Provider) -> HostMemory {
    match provider {
        Provider::Cuda { .. } | Provider::TensorRt { .. } => HostMemory::PageLocked,
        Provider::Cpu | Provider::OpenVino { .. } => HostMemory::Ordinary,
    }
}

/// A session's input allocator and output binding: each batch is written into a tensor from
/// `allocator`, bound, run, and read back from the bound output.
pub(crate) struct BoundIo {
    binding: IoBinding,
    allocator: Allocator,
    output_info: MemoryInfo<'static>,
    memory: HostMemory,
    input: String,
    output: String,
}

impl BoundIo {
    /// Makes the input allocator and output memory for `session` (running on `provider`); fails
    /// where the provider has no such allocator.
    pub(crate) fn new(
        session: &Session,
        provider: &Provider,
        input: &str,
        output: &str,
    ) -> ort::Result<Self> {
        let memory = host_memory(provider);
        let (allocator, output_info) = match (memory, provider) {
            (HostMemory::PageLocked, Provider::Cuda { device_id })
            | (HostMemory::PageLocked, Provider::TensorRt { device_id }) => {
                let pinned = |kind| {
                    MemoryInfo::new(
                        AllocationDevice::CUDA_PINNED,
                        *device_id,
                        AllocatorType::Device,
                        kind,
                    )
                };
                (
                    Allocator::new(session, pinned(MemoryType::CPUInput)?)?,
                    pinned(MemoryType::CPUOutput)?,
                )
            }
            _ => (Allocator::default(), MemoryInfo::default()),
        };
        Ok(Self {
            binding: session.create_binding()?,
            allocator,
            output_info,
            memory,
            input: input.to_string(),
            output: output.to_string(),
        })
    }

    /// Where the buffers live.
    pub(crate) fn memory(&self) -> HostMemory {
        self.memory
    }

    /// Runs `rows` as one batch of shape `shape` and hands the output's shape and values to
    /// `read`. There must be `shape[0]` rows of `shape[1..]` floats each (the tower checks them
    /// before it calls this).
    pub(crate) fn run<R>(
        &mut self,
        session: &mut Session,
        rows: &[Vec<f32>],
        shape: [usize; 4],
        read: impl FnOnce(&[i64], &[f32]) -> Result<R, String>,
    ) -> Result<R, String> {
        let text = |e: ort::Error| e.to_string();
        let mut tensor = Tensor::<f32>::new(&self.allocator, shape).map_err(text)?;
        let (_, buffer) = tensor.try_extract_tensor_mut::<f32>().map_err(text)?;
        let len = shape[1..].iter().product::<usize>();
        for (slot, row) in buffer.chunks_exact_mut(len).zip(rows) {
            slot.copy_from_slice(row);
        }
        self.binding
            .bind_input(&self.input, &tensor)
            .map_err(text)?;
        // Bound afresh for every batch: a bound output keeps the shape of its first run, and the
        // batch size changes from run to run.
        self.binding
            .bind_output_to_device(&self.output, &self.output_info)
            .map_err(text)?;
        let result = session.run_binding(&self.binding).and_then(|outputs| {
            self.binding.synchronize_outputs()?;
            let (shape, values) = outputs[self.output.as_str()].try_extract_tensor::<f32>()?;
            Ok(read(shape, values))
        });
        // Let go of this batch's input and output now rather than at the next batch.
        self.binding.clear();
        result.map_err(text)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_binds_only_where_page_locked_memory_helps() {
        let cuda = Provider::Cuda { device_id: 1 };
        let trt = Provider::TensorRt { device_id: 0 };
        let openvino = Provider::OpenVino {
            device_type: "GPU".into(),
        };
        let auto = IoBindingMode::Auto;
        assert!(auto.binds(&cuda) && auto.binds(&trt));
        assert!(!auto.binds(&Provider::Cpu) && !auto.binds(&openvino));
        assert!(IoBindingMode::On.binds(&Provider::Cpu));
        assert!(!IoBindingMode::Off.binds(&cuda));
        assert_eq!(host_memory(&openvino), HostMemory::Ordinary);
    }

    #[test]
    fn modes_parse_and_bad_ones_name_the_values() {
        assert_eq!("ON".parse::<IoBindingMode>().unwrap(), IoBindingMode::On);
        assert_eq!("off".parse::<IoBindingMode>().unwrap().to_string(), "off");
        assert_eq!(IoBindingMode::default(), IoBindingMode::Auto);
        assert!(
            "pinned"
                .parse::<IoBindingMode>()
                .unwrap_err()
                .contains("auto, on or off")
        );
    }
}
