//! Parse and print an RLBench-sized instruction and answer (h = 5 states of 7 joints, a trace
//! of 45 points, one 8-dimensional action), and run the prefix automaton over the answer.
//!
//! `cargo bench -p llarva-prompt --bench grammar`. Criterion prints throughput in bytes/s;
//! compare with `python3 ../shared/bench/release_parser.py
//! llarva-prompt/tests/data/rlbench_finetune.json`, the release's answer parser, on the
//! same machine.
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use llarva_prompt::{
    AnswerShape, ControlPhrase, Format, ImageSize, Instruction, Point, Response, ResponsePrefix,
};

fn rlbench_instruction() -> Instruction {
    let history = (0..5)
        .map(|t| {
            (0..7)
                .map(|j| ((t * 7 + j) as f64 * 0.3719).sin() * 2.5)
                .map(|v| Format::default().round(v))
                .collect()
        })
        .collect();
    Instruction {
        robot: "Franka".into(),
        control: ControlPhrase::JointVelocity,
        task: "push the maroon button, then push the green button".into(),
        history,
        horizon: Some(1),
        ask_trace: true,
    }
}

fn rlbench_response(with_trace: bool) -> Response {
    let trace = (0..45)
        .map(|i| Point {
            x: 20 + (i * 37) % 90,
            y: 10 + (i * 53) % 110,
        })
        .collect();
    let action = (0..7)
        .map(|j| Format::default().round((j as f64 * 0.917).cos() * 0.08))
        .chain([1.0])
        .collect();
    Response {
        trace: with_trace.then_some(trace),
        actions: vec![action],
    }
}

fn grammar(c: &mut Criterion) {
    let format = Format::default();
    let instruction = rlbench_instruction();
    let instruction_text = instruction.to_text(&format);
    let response = rlbench_response(true);
    let response_text = response.to_text(&format);
    let plain = rlbench_response(false);
    let plain_text = plain.to_text(&format);

    let mut group = c.benchmark_group("instruction");
    group.throughput(Throughput::Bytes(instruction_text.len() as u64));
    group.bench_function("parse", |b| {
        b.iter(|| Instruction::parse(black_box(&instruction_text)).unwrap())
    });
    group.bench_function("print", |b| {
        b.iter(|| black_box(&instruction).to_text(&format))
    });
    group.finish();

    let mut group = c.benchmark_group("answer_with_trace");
    group.throughput(Throughput::Bytes(response_text.len() as u64));
    group.bench_function("parse", |b| {
        b.iter(|| Response::parse(black_box(&response_text)).unwrap())
    });
    group.bench_function("print", |b| {
        b.iter(|| black_box(&response).to_text(&format))
    });
    let shape = AnswerShape::new(1, 8).with_trace(
        59,
        ImageSize {
            width: 128,
            height: 128,
        },
    );
    group.bench_function("prefix_automaton", |b| {
        b.iter(|| {
            let mut prefix = ResponsePrefix::new(shape).unwrap();
            prefix.push_str(black_box(&response_text)).unwrap();
            assert!(prefix.is_complete());
        })
    });
    group.finish();

    // The release's RLBench answers have no trace: the like-for-like peer of release_parser.py.
    let mut group = c.benchmark_group("answer_no_trace");
    group.throughput(Throughput::Bytes(plain_text.len() as u64));
    group.bench_function("parse", |b| {
        b.iter(|| Response::parse(black_box(&plain_text)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, grammar);
criterion_main!(benches);
