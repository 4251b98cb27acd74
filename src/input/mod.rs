//! Turning what a caller sends into what CLIP reads: OpenAI's image transform (decode, resize,
//! centre crop, normalise) and its text cleaning, prompt templates and tokenizer.

pub mod preprocess;
pub mod resize;
pub mod templates;
pub mod tokenize;
