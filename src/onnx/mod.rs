//! ONNX Runtime: finding and loading its library, the execution providers, the two CLIP towers
//! as sessions, I/O binding, and reading a model directory. The only layer that touches `ort`.

pub(crate) mod clip_model;
pub(crate) mod device;
pub(crate) mod fidelity;
pub(crate) mod io_binding;
pub(crate) mod model_dir;
pub(crate) mod runtime;
