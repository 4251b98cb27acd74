//! The Snake world's speed: physics steps without rendering, and rendered frames.
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use reward_train::snake::render::Renderer;
use reward_train::snake::world::{PARTS, Robot, World};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("snake");
    group.throughput(Throughput::Elements(1));
    for robot in [Robot::Snake, Robot::Octopus] {
        let mut world = World::seeded(robot, 0);
        let mut k = 0u32;
        group.bench_function(format!("{robot:?} world step"), |b| {
            b.iter(|| {
                k = k.wrapping_add(1);
                let s = ((k % 50) as f32 / 25.0) - 1.0;
                world.step(&[s, -s, s, -s], &[[s, 0.0, -s]; PARTS]);
            })
        });
        let parts = world.parts();
        let mut renderer = Renderer::default();
        group.bench_function(format!("{robot:?} render 64x64"), |b| {
            b.iter(|| renderer.render(&parts))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
