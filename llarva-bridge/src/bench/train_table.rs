//! `llarva bench --train`'s report as a plain-text table ([`TrainBenchReport::table`]).
use std::fmt::Write;

use super::train::{PeerOutcome, TrainBenchReport};

impl TrainBenchReport {
    /// The report as a plain-text table: one row per training step, ours and the PyTorch
    /// peer's, the ratio, then the pointing model's parts and any peer that did not run.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "training steps{}, {} matmul threads (RAYON_NUM_THREADS={}, CANDLE_NUM_THREADS={})",
            if self.quick {
                " (quick: rough figures)"
            } else {
                ""
            },
            self.threads,
            self.rayon_num_threads.as_deref().unwrap_or("unset"),
            self.candle_num_threads.as_deref().unwrap_or("unset")
        );
        let _ = writeln!(
            s,
            "matmul peak ({0}x{0}x{0} f32): {1:.1} GFLOP/s",
            self.matmul.size, self.matmul.gflops
        );
        match &self.torch {
            Some(torch) => {
                let _ = writeln!(
                    s,
                    "PyTorch peers: {} ({})",
                    torch.python.display(),
                    torch.version
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "PyTorch peers: not run (--torch PYTHON runs them in the same run)"
                );
            }
        }
        let _ = writeln!(
            s,
            "\n  {:<22} {:>10} {:>5} {:>10} {:>9} {:>9} {:>6} | {:>9} {:>9} {:>6} | {:>6}",
            "model",
            "parameters",
            "batch",
            "GFLOP/step",
            "step ms",
            "samples/s",
            "peak",
            "torch ms",
            "samples/s",
            "peak",
            "ratio"
        );
        let mut notes = Vec::new();
        for row in &self.rows {
            let ours = format!(
                "  {:<22} {:>10} {:>5} {:>10.2} {:>9.1} {:>9.2} {:>5.1}%",
                row.model,
                row.parameters,
                row.batch,
                row.flops_per_step / 1e9,
                row.step_ms,
                row.samples_per_s,
                100.0 * row.share_of_peak
            );
            let theirs = match row.torch.as_ref().map(|p| &p.outcome) {
                Some(PeerOutcome::Measured {
                    samples_per_s,
                    step_ms,
                    parameters,
                    share_of_peak,
                    ratio,
                    ..
                }) => {
                    if let Some(p) = parameters.filter(|&p| p != row.parameters) {
                        notes.push(format!(
                            "{}: the peer has {p} parameters, ours {}",
                            row.model, row.parameters
                        ));
                    }
                    format!(
                        "{:>9.1} {:>9.2} {:>5.1}% | {:>5.2}x",
                        step_ms,
                        samples_per_s,
                        100.0 * share_of_peak,
                        ratio
                    )
                }
                Some(PeerOutcome::Missing { .. }) => format!("{:>26} |", "peer missing"),
                Some(PeerOutcome::Failed { .. }) => format!("{:>26} |", "peer failed"),
                None => format!("{:>26} |", "-"),
            };
            let _ = writeln!(s, "{ours} | {theirs}");
        }
        let _ = writeln!(s);
        for row in &self.rows {
            let _ = writeln!(
                s,
                "  {}: {}, {} steps timed",
                row.model, row.shape, row.steps
            );
        }
        let c = &self.conv;
        let l = &c.layout;
        let _ = writeln!(
            s,
            "  llarva-tiny-conv: {} prompt, {} image and {} answer tokens a sequence, {} of \
             them supervised; the tower and projector, forward and backward alone, {:.0} ms \
             ({:.0} % of the step); tower, projector and pointer {:.1} % of the step's FLOPs \
             (tower {:.2}, pointer {:.3} GFLOP)",
            l.prompt_tokens,
            l.image_tokens,
            l.answer_tokens,
            l.supervised,
            c.tower_ms,
            100.0 * c.tower_share,
            100.0 * c.tower_pointer_flop_share,
            c.flops.tower / 1e9,
            c.flops.pointer / 1e9
        );
        let _ = writeln!(
            s,
            "  FLOPs from the shapes (matrix products and convolutions, forward and backward); \
             peak: that rate at the median step over the matmul peak; ratio: ours / PyTorch's \
             samples/s"
        );
        for row in &self.rows {
            if let Some(peer) = &row.torch {
                if let PeerOutcome::Missing { message } | PeerOutcome::Failed { message } =
                    &peer.outcome
                {
                    notes.push(format!("{}: {message}", row.model));
                }
            }
        }
        for note in notes {
            let _ = writeln!(s, "  note: {note}");
        }
        s
    }
}
