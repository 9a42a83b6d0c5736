//! Simulator throughput: physics steps per task scene, 128 x 128 renders, and full control steps
//! (expert action, physics substeps, rendering) per second.
//!
//! `cargo bench -p llarva-sim --bench sim`
#![allow(clippy::unwrap_used, missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use llarva_sim::{
    render, CameraSpec, Env, EnvConfig, ExpertPolicy, Policy, RenderSettings, Scene, Task, World,
};

fn scene(task: Task) -> World {
    let mut world = World::builder().build().unwrap();
    Scene::build(task, &mut world, 0).unwrap();
    world.settle(10);
    world
}

fn physics(c: &mut Criterion) {
    let mut group = c.benchmark_group("physics_step");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    for task in Task::ALL {
        let mut world = scene(task);
        group.bench_function(task.name(), |b| b.iter(|| world.physics_step()));
    }
    group.finish();
}

fn rendering(c: &mut Criterion) {
    let mut group = c.benchmark_group("render_128x128");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    let camera = CameraSpec::front().camera().unwrap();
    for (name, shadows) in [("shadows", true), ("no_shadows", false)] {
        let settings = RenderSettings {
            shadows,
            ..RenderSettings::default()
        };
        let world = scene(Task::StackBlocks);
        group.bench_function(name, |b| b.iter(|| render(&world, &camera, &settings)));
    }
    group.finish();
}

fn control(c: &mut Criterion) {
    let mut group = c.benchmark_group("control_step");
    group.throughput(Throughput::Elements(1));
    group.sample_size(20);
    for (name, render_images) in [("with_render", true), ("physics_only", false)] {
        let mut env = Env::new(EnvConfig {
            render_images,
            ..EnvConfig::default()
        })
        .unwrap();
        let mut expert = ExpertPolicy::new();
        let mut obs = env.reset(Task::PickAndLift, 0).unwrap();
        expert.reset(&env).unwrap();
        let mut seed = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                let action = expert.act(&obs).unwrap().remove(0);
                let out = env.step(&action).unwrap();
                obs = out.observation;
                if out.done {
                    seed += 1;
                    obs = env.reset(Task::PickAndLift, seed).unwrap();
                    expert.reset(&env).unwrap();
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, physics, rendering, control);
criterion_main!(benches);
