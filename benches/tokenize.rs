//! Tokenization cost: cleaning plus BPE of instructions of typical and maximal length.
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use reward_server::tokenize::{ClipTokenizer, clean};

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny-clip/tokenizer.json");
    let tok = ClipTokenizer::from_file(&path, 77).unwrap();
    let short = "a green snake shaped as the letter L";
    let long = "pick up the “red” block &amp; place it in the bowl next to the ﬁsh ".repeat(8);
    c.bench_function("clean short instruction", |b| b.iter(|| clean(short)));
    c.bench_function("tokenize short instruction", |b| {
        b.iter(|| tok.encode(short).unwrap())
    });
    c.bench_function("tokenize overlong instruction", |b| {
        b.iter(|| tok.encode(&long).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
