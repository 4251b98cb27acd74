//! ONNX Runtime: finding and loading its library, the execution providers, the two CLIP towers
//! as sessions, I/O binding, and reading a model directory. The only layer that touches `ort`.

pub mod clip_model;
pub mod device;
pub mod io_binding;
pub mod model_dir;
pub mod runtime;
