//! How to multiply by a 7B model's weights on a CPU: one decoder MLP projection (4096 -> 11008),
//! at one row (a decode step) and at 680 rows (a LLaVA prompt's prefill), with the weight in
//! f32, in f16 (the activations cast to f16, or the weight widened to f32 for each product), and
//! quantised to Q8_0. Prints the median milliseconds of each and the bytes the weight takes.
//!
//! `cargo run --release -p llarva-research --example half_matmul -- [ROWS...]`
#![allow(missing_docs, clippy::unwrap_used)]

use std::time::Instant;

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{DType, Device, Module, Tensor};

fn median_ms(mut f: impl FnMut(), reps: usize) -> f64 {
    f();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() {
    let rows: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let rows = if rows.is_empty() { vec![1, 680] } else { rows };
    let dev = Device::Cpu;
    let (k, n) = (4096, 11008);
    let w = Tensor::randn(0f32, 0.02, (n, k), &dev).unwrap();
    let w16 = w.to_dtype(DType::F16).unwrap();
    let q = QMatMul::from_qtensor(QTensor::quantize(&w, GgmlDType::Q8_0).unwrap()).unwrap();
    println!(
        "weight {n} x {k}: f32 {} MB, f16 {} MB, Q8_0 {} MB",
        n * k * 4 / 1_000_000,
        n * k * 2 / 1_000_000,
        n * k * 34 / 32 / 1_000_000
    );
    for m in rows {
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
        let reps = if m == 1 { 21 } else { 5 };
        let exact = x.matmul(&w.t().unwrap()).unwrap();
        let f32_ms = median_ms(
            || {
                x.matmul(&w.t().unwrap()).unwrap();
            },
            reps,
        );
        let mut y16 = None;
        let f16_ms = median_ms(
            || {
                let y = x
                    .to_dtype(DType::F16)
                    .unwrap()
                    .matmul(&w16.t().unwrap())
                    .unwrap()
                    .to_dtype(DType::F32)
                    .unwrap();
                y16 = Some(y);
            },
            reps,
        );
        let mut y16t = None;
        let f16t_ms = median_ms(
            || {
                let x16 = x.to_dtype(DType::F16).unwrap();
                let y = w16
                    .matmul(&x16.t().unwrap())
                    .unwrap()
                    .t()
                    .unwrap()
                    .to_dtype(DType::F32)
                    .unwrap();
                y16t = Some(y);
            },
            reps,
        );
        let widen_ms = median_ms(
            || {
                let w = w16.to_dtype(DType::F32).unwrap();
                x.matmul(&w.t().unwrap()).unwrap();
            },
            reps,
        );
        let mut yq = None;
        let q8_ms = median_ms(
            || {
                yq = Some(q.forward(&x).unwrap());
            },
            reps,
        );
        let err = |y: &Tensor| {
            (y - &exact)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let scale = exact
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        println!(
            "{m:4} rows: f32 {f32_ms:8.2} ms | f16 x f16 {f16_ms:8.2} ms (max err {:.1e}) | \
             f16 as W x^T {f16t_ms:8.2} ms (max err {:.1e}) | \
             f16 widened to f32 {widen_ms:8.2} ms | Q8_0 {q8_ms:8.2} ms (max err {:.1e}); |y| max {scale:.2}",
            err(y16.as_ref().unwrap()),
            err(y16t.as_ref().unwrap()),
            err(yq.as_ref().unwrap()),
        );
    }
}
