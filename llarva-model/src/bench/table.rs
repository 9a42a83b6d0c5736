//! The benchmark report as a plain-text table ([`ModelBenchReport::table`]).
use super::{ModelBenchReport, TrainingFigure, DECODER_SUPERVISED};

impl ModelBenchReport {
    /// The report as a plain-text table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "llarva-tiny, random weights, {} parameters, {} matmul threads \
             (RAYON_NUM_THREADS={}, CANDLE_NUM_THREADS={})",
            self.parameters,
            self.threads,
            self.rayon_num_threads.as_deref().unwrap_or("unset"),
            self.candle_num_threads.as_deref().unwrap_or("unset")
        );
        let _ = writeln!(
            s,
            "matmul peak ({0}x{0}x{0} f32): {1:.1} GFLOP/s",
            self.matmul.size, self.matmul.gflops
        );
        let _ = writeln!(s, "\ntraining (full AdamW step)");
        let _ = writeln!(
            s,
            "  {:<10} {:>9} {:>6} {:>10} {:>10} {:>14}",
            "kernels", "positions", "batch", "step ms", "samples/s", "share of peak"
        );
        for t in &self.training {
            training_row(&mut s, t);
        }
        let _ = writeln!(s, "  layer / reference: {:.2}x", self.training_speedup);
        let _ = writeln!(
            s,
            "\ndecoder alone ({} parameters: no vision tower, 64 image embeddings, loss on {})",
            self.decoder_parameters, DECODER_SUPERVISED
        );
        let _ = writeln!(
            s,
            "  {:<10} {:>9} {:>6} {:>10} {:>10} {:>14}",
            "kernels", "positions", "batch", "step ms", "samples/s", "share of peak"
        );
        for t in &self.decoder_training {
            training_row(&mut s, t);
        }
        let _ = writeln!(s, "\npredict (full path)");
        let _ = writeln!(
            s,
            "  {:<28} {:>7} {:>7} {:>9} {:>8} {:>8} {:>13} {:>12} {:>19}",
            "case",
            "prompt",
            "answer",
            "forwards",
            "p50 ms",
            "p95 ms",
            "ms/ctrl step",
            "mask us/tok",
            "p50, every token"
        );
        for p in &self.predict {
            let _ = writeln!(
                s,
                "  {:<28} {:>7} {:>7} {:>9} {:>8.1} {:>8.1} {:>13.2} {:>12.1} {:>19.1}",
                p.case,
                p.prompt_positions,
                p.answer_tokens,
                p.forwards,
                p.p50_ms,
                p.p95_ms,
                p.per_control_step_ms,
                p.mask_us_per_token,
                p.p50_ms_every_token
            );
        }
        let d = &self.decoder;
        let _ = writeln!(s, "\nthe pieces of a predict call (inference)");
        let _ = writeln!(
            s,
            "  vision tower and projector, one image: {:.1} ms",
            d.vision_ms
        );
        let _ = writeln!(
            s,
            "  prefill {} positions: {:.1} ms, {:.0} tokens/s",
            d.prefill_positions, d.prefill_ms, d.prefill_tokens_per_s
        );
        let _ = writeln!(
            s,
            "  decode: {:.2} ms/token, {:.0} tokens/s",
            d.decode_ms, d.decode_tokens_per_s
        );
        let _ = writeln!(
            s,
            "  forward of {} positions: ours {:.1} ms, candle stock llama {:.1} ms: {:.2}x",
            d.stock_positions, d.ours_forward_ms, d.stock_forward_ms, d.speedup_vs_stock
        );
        s
    }
}

/// One row of a training table.
fn training_row(s: &mut String, t: &TrainingFigure) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "  {:<10} {:>9} {:>6} {:>10.1} {:>10.2} {:>13.1}%",
        format!("{:?}", t.kernels).to_lowercase(),
        t.positions,
        t.batch,
        t.step_ms,
        t.samples_per_s,
        100.0 * t.share_of_peak
    );
}
