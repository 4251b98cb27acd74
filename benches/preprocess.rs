//! Preprocessing cost per frame: a 640x480 JPEG and a 64x64 raw frame to a 224 tensor.

use criterion::{Criterion, criterion_group, criterion_main};
#[path = "fixtures/mod.rs"]
mod fixtures;

use fixtures::synthetic_jpeg_640x480;
use reward_server::preprocess::{ImageConfig, ImageData, Preprocessor};

fn frame_64() -> ImageData {
    let rgb = (0..64 * 64)
        .flat_map(|i| [(i % 251) as u8, (i % 13 * 19) as u8, 200])
        .collect();
    ImageData::Raw {
        width: 64,
        height: 64,
        rgb,
    }
}

fn bench(c: &mut Criterion) {
    let pre = Preprocessor::new(ImageConfig::default(), u64::MAX);
    let jpeg = ImageData::Encoded(synthetic_jpeg_640x480());
    let raw = frame_64();
    c.bench_function("preprocess jpeg 640x480 -> 224", |b| {
        b.iter(|| pre.preprocess(&jpeg).unwrap())
    });
    c.bench_function("preprocess raw 64x64 -> 224", |b| {
        b.iter(|| pre.preprocess(&raw).unwrap())
    });
    let ImageData::Encoded(bytes) = &jpeg else {
        unreachable!()
    };
    c.bench_function("decode jpeg 640x480 only", |b| {
        b.iter(|| pre.decode(bytes).unwrap())
    });
    let decoded = pre.decode(bytes).unwrap();
    let raw640 = ImageData::Raw {
        width: 640,
        height: 480,
        rgb: decoded.into_raw(),
    };
    c.bench_function("preprocess raw 640x480 -> 224", |b| {
        b.iter(|| pre.preprocess(&raw640).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
