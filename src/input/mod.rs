//! Turning what a caller sends into what CLIP reads: OpenAI's image transform (decode, resize,
//! centre crop, normalise) and its text cleaning, prompt templates and tokenizer.

pub(crate) mod preprocess;
pub(crate) mod resize;
pub(crate) mod templates;
pub(crate) mod tokenize;
