//! The two CLIP towers as ONNX Runtime sessions.
//!
//! Each tower owns one `ort::Session` and implements [`BatchModel`], so a batcher thread can own
//! it. Input and output names are read from the graph, not assumed. Rows come back
//! L2-normalised: every embedding the server hands out is a unit vector.

use std::path::Path;

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, TensorRef, ValueType};

use crate::engine::batcher::BatchModel;
use crate::error::StartupError;
use crate::onnx::device::{Device, Provider, ProviderOptions};
use crate::onnx::io_binding::{BoundIo, IoBindingMode};
use crate::recipe::similarity::l2_normalize;

/// How each tower's ONNX session runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionOptions {
    /// Intra-op threads.
    pub threads: usize,
    /// Let idle intra-op threads spin for new work (ONNX Runtime's default). Measured on a 2-core
    /// machine it cuts single-caller latency by a fifth; turn it off where cores are shared.
    pub spinning: bool,
    /// The execution providers to try ([`crate::device`]).
    pub device: Device,
    /// Their settings.
    pub provider_options: ProviderOptions,
    /// Whether the vision tower binds its input and output ([`crate::io_binding`]).
    pub io_binding: IoBindingMode,
}

impl SessionOptions {
    /// `threads` intra-op threads with spinning, on the CPU.
    pub fn cpu(threads: usize) -> Self {
        Self {
            threads,
            spinning: true,
            device: Device::default(),
            provider_options: ProviderOptions::default(),
            io_binding: IoBindingMode::default(),
        }
    }
}

/// Opens one ONNX graph on the first provider of `options.device` that runs.
fn open_session(
    env: &Environment,
    path: &Path,
    options: &SessionOptions,
) -> Result<(Session, Provider), StartupError> {
    let fail = |e: &dyn std::fmt::Display| StartupError::malformed(path, e);
    let builder = Session::builder(env)
        .map_err(|e| fail(&e))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| fail(&e))?
        .with_intra_threads(options.threads.max(1))
        .map_err(|e| fail(&e))?
        .with_intra_op_spinning(options.spinning)
        .map_err(|e| fail(&e))?;
    let (mut builder, provider) = crate::onnx::device::apply(
        builder,
        &options.device,
        &options.provider_options,
        options.threads,
    )?;
    let session = builder.commit_from_file(path).map_err(|e| fail(&e))?;
    Ok((session, provider))
}

/// Finds the input called `name`, or the only input of element type `ty`.
fn find_input(
    session: &Session,
    path: &Path,
    name: &str,
    ty: TensorElementType,
) -> Result<(String, Vec<i64>), StartupError> {
    let inputs = session.inputs();
    let by_name = inputs.iter().find(|i| i.name() == name);
    let by_type: Vec<_> = inputs
        .iter()
        .filter(|i| i.dtype().tensor_type() == Some(ty))
        .collect();
    let outlet = by_name
        .or(if by_type.len() == 1 {
            Some(by_type[0])
        } else {
            None
        })
        .ok_or_else(|| {
            let names: Vec<_> = inputs.iter().map(|i| i.name().to_string()).collect();
            StartupError::malformed(
                path,
                format!("graph has no input `{name}` (inputs: {names:?})"),
            )
        })?;
    let shape = match outlet.dtype() {
        ValueType::Tensor { ty: t, shape, .. } if *t == ty => shape.iter().copied().collect(),
        other => {
            return Err(StartupError::malformed(
                path,
                format!(
                    "input `{}` is {other}, expected a {ty} tensor",
                    outlet.name()
                ),
            ));
        }
    };
    Ok((outlet.name().to_string(), shape))
}

/// Finds the output called `name`, or the only output.
fn find_output(session: &Session, path: &Path, name: &str) -> Result<String, StartupError> {
    let outputs = session.outputs();
    if let Some(o) = outputs.iter().find(|o| o.name() == name) {
        return Ok(o.name().to_string());
    }
    match outputs {
        [only] => Ok(only.name().to_string()),
        _ => {
            let names: Vec<_> = outputs.iter().map(|o| o.name().to_string()).collect();
            Err(StartupError::malformed(
                path,
                format!("graph has no output `{name}` (outputs: {names:?})"),
            ))
        }
    }
}

/// Splits a `[n, d]` output into `n` normalised rows.
fn normalised_rows(shape: &[i64], data: &[f32], n: usize) -> Result<Vec<Vec<f32>>, String> {
    if shape.len() != 2 || shape[0] as usize != n || shape[1] <= 0 {
        return Err(format!(
            "expected an output of shape [{n}, D], got {shape:?}"
        ));
    }
    Ok(data
        .chunks_exact(shape[1] as usize)
        .map(|row| {
            let mut row = row.to_vec();
            l2_normalize(&mut row);
            row
        })
        .collect())
}

/// The image encoder: `pixel_values [N, 3, S, S]` to `image_embeds [N, D]`.
pub struct VisionTower {
    session: Session,
    provider: Provider,
    /// `Some` when the session runs through I/O binding.
    bound: Option<BoundIo>,
    input: String,
    output: String,
    size: usize,
    /// The batch's input, kept between runs, so a batch tensor (1.5 MiB at batch 32 on a 64 px
    /// model, 19 MiB on a 224 px one) is not allocated afresh for every run.
    batch: Vec<f32>,
}

impl VisionTower {
    /// The execution provider the session runs on.
    pub fn provider(&self) -> &Provider {
        &self.provider
    }

    /// Where the bound input and output live, when the session is bound.
    pub fn io_binding(&self) -> Option<crate::onnx::io_binding::HostMemory> {
        self.bound.as_ref().map(BoundIo::memory)
    }

    /// Loads the vision graph for `size x size` inputs and checks that it runs.
    pub fn load(
        env: &Environment,
        path: &Path,
        options: &SessionOptions,
        size: u32,
    ) -> Result<Self, StartupError> {
        let (session, provider) = open_session(env, path, options)?;
        let (input, shape) =
            find_input(&session, path, "pixel_values", TensorElementType::Float32)?;
        let size = size as usize;
        if shape.len() != 4
            || shape[1..]
                .iter()
                .zip([3, size, size])
                .any(|(&d, want)| d >= 0 && d as usize != want)
        {
            return Err(StartupError::malformed(
                path,
                format!(
                    "input `{input}` has shape {shape:?}, expected [N, 3, {size}, {size}] from preprocessor_config.json"
                ),
            ));
        }
        let output = find_output(&session, path, "image_embeds")?;
        let bound = if options.io_binding.binds(&provider) {
            match BoundIo::new(&session, &provider, &input, &output) {
                Ok(bound) => Some(bound),
                // `auto` asked for a saving, not for binding: a provider that cannot bind runs
                // plain. `on` was asked for by name, so it stops start-up.
                Err(e) if options.io_binding == IoBindingMode::Auto => {
                    tracing::warn!(device = %provider, error = %e, "I/O binding unavailable; the vision tower runs without it");
                    None
                }
                Err(e) => {
                    return Err(StartupError::malformed(
                        path,
                        format!("--io-binding on: cannot bind the session on {provider}: {e}"),
                    ));
                }
            }
        } else {
            None
        };
        Ok(Self {
            session,
            provider,
            bound,
            input,
            output,
            size,
            batch: Vec::new(),
        })
    }

    /// Floats in one input image.
    pub fn input_len(&self) -> usize {
        3 * self.size * self.size
    }
}

impl BatchModel for VisionTower {
    type Input = Vec<f32>;

    fn run(&mut self, inputs: &[Vec<f32>]) -> Result<Vec<Vec<f32>>, String> {
        let n = inputs.len();
        let len = self.input_len();
        if let Some(i) = inputs.iter().position(|x| x.len() != len) {
            return Err(format!(
                "input {i} has {} floats, expected {len}",
                inputs[i].len()
            ));
        }
        let shape = [n, 3, self.size, self.size];
        if let Some(bound) = &mut self.bound {
            return bound.run(&mut self.session, inputs, shape, |dims, values| {
                normalised_rows(dims, values, n)
            });
        }
        self.batch.clear();
        for x in inputs {
            self.batch.extend_from_slice(x);
        }
        let tensor = TensorRef::from_array_view((shape, self.batch.as_slice()))
            .map_err(|e| e.to_string())?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])
            .map_err(|e| e.to_string())?;
        let (shape, values) = outputs[self.output.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(|e| e.to_string())?;
        normalised_rows(shape, values, n)
    }
}

/// The text encoder: `input_ids [N, L]` (and `attention_mask` if the graph has it) to
/// `text_embeds [N, D]`.
pub struct TextTower {
    session: Session,
    provider: Provider,
    ids_input: String,
    mask_input: Option<String>,
    output: String,
    /// `Some(L)` when the graph's sequence axis is fixed, or when padding to full length is asked for.
    fixed_len: Option<usize>,
}

impl TextTower {
    /// The execution provider the session runs on.
    pub fn provider(&self) -> &Provider {
        &self.provider
    }

    /// Loads the text graph. With `pad_full`, every batch is padded to `context_length` even where
    /// the graph would take shorter rows (used to measure what padding to the longest row saves).
    pub fn load(
        env: &Environment,
        path: &Path,
        options: &SessionOptions,
        context_length: usize,
        pad_full: bool,
    ) -> Result<Self, StartupError> {
        let (session, provider) = open_session(env, path, options)?;
        let (ids_input, shape) = find_input(&session, path, "input_ids", TensorElementType::Int64)?;
        if shape.len() != 2 {
            return Err(StartupError::malformed(
                path,
                format!("input `{ids_input}` has shape {shape:?}, expected [N, L]"),
            ));
        }
        let graph_len = (shape[1] > 0).then_some(shape[1] as usize);
        if let Some(l) = graph_len
            && l < context_length
        {
            return Err(StartupError::malformed(
                path,
                format!(
                    "input `{ids_input}` takes {l} tokens but config.json says the context is {context_length}"
                ),
            ));
        }
        let mask_input = session
            .inputs()
            .iter()
            .find(|i| i.name() == "attention_mask")
            .map(|i| i.name().to_string());
        let output = find_output(&session, path, "text_embeds")?;
        let fixed_len = graph_len.or(pad_full.then_some(context_length));
        Ok(Self {
            session,
            provider,
            ids_input,
            mask_input,
            output,
            fixed_len,
        })
    }
}

/// Pads token rows with zeros (OpenAI's padding) to `width`, with the matching attention mask.
pub(crate) fn pad_rows(rows: &[Vec<i64>], width: usize) -> (Vec<i64>, Vec<i64>) {
    let mut ids = vec![0i64; rows.len() * width];
    let mut mask = vec![0i64; rows.len() * width];
    for (r, row) in rows.iter().enumerate() {
        ids[r * width..r * width + row.len()].copy_from_slice(row);
        mask[r * width..r * width + row.len()].fill(1);
    }
    (ids, mask)
}

impl BatchModel for TextTower {
    type Input = Vec<i64>;

    fn run(&mut self, inputs: &[Vec<i64>]) -> Result<Vec<Vec<f32>>, String> {
        let n = inputs.len();
        let longest = inputs.iter().map(Vec::len).max().unwrap_or(0);
        let width = self.fixed_len.unwrap_or(longest);
        if longest > width || longest == 0 {
            return Err(format!(
                "token rows of length {longest} do not fit the graph's {width}"
            ));
        }
        let (ids, mask) = pad_rows(inputs, width);
        let ids =
            TensorRef::from_array_view(([n, width], ids.as_slice())).map_err(|e| e.to_string())?;
        let outputs = match &self.mask_input {
            Some(mask_name) => {
                let mask = TensorRef::from_array_view(([n, width], mask.as_slice()))
                    .map_err(|e| e.to_string())?;
                self.session
                    .run(ort::inputs![self.ids_input.as_str() => ids, mask_name.as_str() => mask])
            }
            None => self
                .session
                .run(ort::inputs![self.ids_input.as_str() => ids]),
        }
        .map_err(|e| e.to_string())?;
        let (shape, values) = outputs[self.output.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(|e| e.to_string())?;
        normalised_rows(shape, values, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_fills_zeros_and_masks() {
        let (ids, mask) = pad_rows(&[vec![5, 6, 7], vec![8]], 4);
        assert_eq!(ids, vec![5, 6, 7, 0, 8, 0, 0, 0]);
        assert_eq!(mask, vec![1, 1, 1, 0, 1, 0, 0, 0]);
    }

    #[test]
    fn rows_are_split_and_normalised() {
        let rows = normalised_rows(&[2, 2], &[3.0, 4.0, 0.0, 2.0], 2).unwrap();
        assert_eq!(rows, vec![vec![0.6, 0.8], vec![0.0, 1.0]]);
        assert!(normalised_rows(&[3, 2], &[0.0; 6], 2).is_err());
    }
}
