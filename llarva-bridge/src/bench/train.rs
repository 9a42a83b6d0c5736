//! `llarva bench --train`: the training step of every model the project trains, at the
//! shipped shapes, with its PyTorch peer measured in the same run where a Python with torch
//! is given.
//!
//! The models, in the order they are measured (each followed by its peer, so that the two
//! figures of a ratio are taken minutes apart at most):
//! - the keyframe U-Net ([`llarva_keyframe::bench`]): the shipped configuration
//!   (`models/llarva-tiny/adapters/keyframe/height`), batch 16; peer
//!   [`KEYFRAME_PEER`];
//! - llarva-tiny, the whole model and the decoder alone ([`llarva_model::bench::training`],
//!   [`llarva_model::bench::decoder_training`]; the `Layer` kernels), 256 positions x 8; peer
//!   [`LLARVA_PEER`];
//! - the LLARVA keyframe model that points ([`llarva_model::bench::conv_training`]:
//!   llarva-tiny-conv with the fed-value loss), batch 32 of reach_target keyframe examples;
//!   peer [`CONV_PEER`], given this batch's sequence layout.
//!
//! Each figure is the median step of a full optimizer step (forward, backward, gradient norm,
//! AdamW) on a batch built before the timing. The U-Net's step also builds its input images
//! and targets from the frames, as `llarva train-keyframes` does; the peers get tensors
//! ready-made. FLOPs are counted from the shapes (each module's documentation says how; the
//! attention products and elementwise work are not counted), and the share of the matmul peak
//! is the step's FLOP rate over the peak measured at the start of the same run. A ratio is
//! ours over the peer's samples/s, each at its median step.
use std::path::PathBuf;

use anyhow::Context;
use llarva_keyframe::bench::{time_training_steps, StepBench};
use llarva_keyframe::KeyframeConfig;
use llarva_model::bench::{self as model_bench, BenchConfig, ConvTrainingFigure, MatmulPeak};
use llarva_model::{Kernels, LlarvaConfig};
use serde::{Deserialize, Serialize};

use super::peers::{
    check_python, find_peer, read_figure, repository, run_peer, PeerFormat, CONV_PEER,
    KEYFRAME_PEER, LLARVA_PEER,
};

/// The shipped keyframe configuration, inside the repository.
pub const SHIPPED_KEYFRAME: &str = "models/llarva-tiny/adapters/keyframe/height";

/// The PyTorch side of the run.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchPeers {
    /// The Python that runs the peers (one with torch).
    pub python: PathBuf,
    /// The folders the peer scripts are looked for in, in order.
    pub dirs: Vec<PathBuf>,
    /// Each peer figure's timed window, in seconds.
    pub seconds: f64,
    /// Untimed steps before each window.
    pub warmup: usize,
}

impl TorchPeers {
    /// Peers run by `python`, looked for in `dir` or else in
    /// [`default_peer_dirs`](super::peers::default_peer_dirs); windows of 30 s after two
    /// untimed steps (`quick`: 3 s after one).
    pub fn new(python: PathBuf, dir: Option<PathBuf>, quick: bool) -> TorchPeers {
        TorchPeers {
            python,
            dirs: dir.map_or_else(super::peers::default_peer_dirs, |d| vec![d]),
            seconds: if quick { 3.0 } else { 30.0 },
            warmup: if quick { 1 } else { 2 },
        }
    }
}

/// What `llarva bench --train` measures.
#[derive(Debug, Clone)]
pub struct TrainBenchSettings {
    /// Few steps: a check that everything runs; the figures are rough.
    pub quick: bool,
    /// The side of the square matmul whose best time is the peak.
    pub matmul_size: usize,
    /// The keyframe U-Net's shape.
    pub keyframe: KeyframeConfig,
    /// Its examples per step.
    pub keyframe_batch: usize,
    /// llarva-tiny's steps: positions per sequence, sequences per step.
    pub tiny: BenchConfig,
    /// The LLARVA keyframe model that points.
    pub conv: LlarvaConfig,
    /// Its examples per step.
    pub conv_batch: usize,
    /// The PyTorch peers, if they run.
    pub torch: Option<TorchPeers>,
}

impl TrainBenchSettings {
    /// The shipped shapes: the keyframe U-Net of [`SHIPPED_KEYFRAME`] at batch 16,
    /// llarva-tiny at 256 positions x 8, llarva-tiny-conv at batch 32.
    ///
    /// # Errors
    /// When the shipped keyframe configuration cannot be read.
    pub fn shipped(quick: bool, torch: Option<TorchPeers>) -> anyhow::Result<TrainBenchSettings> {
        let file = repository()
            .join(SHIPPED_KEYFRAME)
            .join(llarva_keyframe::KEYFRAME_CONFIG);
        let text = std::fs::read_to_string(&file).with_context(|| {
            format!(
                "cannot read the shipped keyframe model's {}",
                file.display()
            )
        })?;
        let keyframe = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a keyframe configuration", file.display()))?;
        Ok(TrainBenchSettings {
            quick,
            matmul_size: 1024,
            keyframe,
            keyframe_batch: 16,
            tiny: BenchConfig {
                quick,
                ..BenchConfig::default()
            },
            conv: model_bench::llarva_tiny_conv_config()?,
            conv_batch: model_bench::CONV_BATCH,
            torch,
        })
    }
}

/// One training step's figure, ours and, where it ran, the peer's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainRow {
    /// The model.
    pub model: String,
    /// What one step holds.
    pub shape: String,
    /// Trainable parameters.
    pub parameters: usize,
    /// Examples per step.
    pub batch: usize,
    /// Steps timed.
    pub steps: usize,
    /// The median step, in ms.
    pub step_ms: f64,
    /// Examples per second at the median step.
    pub samples_per_s: f64,
    /// FLOPs of one step, counted from the shapes.
    pub flops_per_step: f64,
    /// The median step's FLOP rate over the run's matmul peak.
    pub share_of_peak: f64,
    /// The PyTorch peer (`None`: no `--torch`).
    pub torch: Option<PeerFigure>,
}

impl TrainRow {
    /// Ours over the peer's samples/s, where the peer was measured.
    pub fn ratio(&self) -> Option<f64> {
        match &self.torch.as_ref()?.outcome {
            PeerOutcome::Measured { samples_per_s, .. } => Some(self.samples_per_s / samples_per_s),
            _ => None,
        }
    }
}

/// The PyTorch peer of one row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerFigure {
    /// The script (its name alone when it was not found).
    pub script: PathBuf,
    /// What came of it.
    #[serde(flatten)]
    pub outcome: PeerOutcome,
}

/// What came of running a peer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum PeerOutcome {
    /// It ran and printed its figure.
    Measured {
        /// Examples per second at its median step.
        samples_per_s: f64,
        /// Its median step, in ms.
        step_ms: f64,
        /// Its trainable parameters, as it printed them.
        parameters: Option<usize>,
        /// The row's FLOPs at its median step, over the run's matmul peak.
        share_of_peak: f64,
        /// Ours over its samples/s.
        ratio: f64,
        /// The line the figure was read from.
        line: String,
    },
    /// The script is in none of the peer folders.
    Missing {
        /// Which folders were looked in.
        message: String,
    },
    /// It could not be run, failed, or printed no figure.
    Failed {
        /// Why, with the end of what it printed.
        message: String,
    },
}

/// The Python that ran the peers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TorchInfo {
    /// Its path, as given.
    pub python: PathBuf,
    /// What it says of its torch ("torch 2.x, N threads").
    pub version: String,
}

/// Everything `llarva bench --train` measures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainBenchReport {
    /// Few steps were timed.
    pub quick: bool,
    /// Threads of candle's matmuls.
    pub threads: usize,
    /// `RAYON_NUM_THREADS` as set for the run.
    pub rayon_num_threads: Option<String>,
    /// `CANDLE_NUM_THREADS` as set for the run.
    pub candle_num_threads: Option<String>,
    /// The matmul peak, measured first.
    pub matmul: MatmulPeak,
    /// The peers' Python, when they ran.
    pub torch: Option<TorchInfo>,
    /// One row per training step: the keyframe U-Net, llarva-tiny whole and decoder alone,
    /// llarva-tiny-conv.
    pub rows: Vec<TrainRow>,
    /// llarva-tiny-conv's step in detail: its sequences' layout, FLOPs by part and the
    /// tower's share.
    pub conv: ConvTrainingFigure,
}

impl TrainBenchReport {
    /// Every peer that is missing or failed, as one error (`Ok` when each ran or none was
    /// asked for): what a command ends with after printing the report.
    ///
    /// # Errors
    /// Naming each script and why.
    pub fn check_peers(&self) -> anyhow::Result<()> {
        let mut problems: Vec<String> = Vec::new();
        for row in &self.rows {
            if let Some(peer) = &row.torch {
                if let PeerOutcome::Missing { message } | PeerOutcome::Failed { message } =
                    &peer.outcome
                {
                    if !problems.contains(message) {
                        problems.push(message.clone());
                    }
                }
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            anyhow::bail!("PyTorch peers did not run: {}", problems.join("; "))
        }
    }
}

/// Runs `script` of `peers` and reads one figure per `(row, format)`, filling each row's
/// [`TrainRow::torch`].
fn measure_peer(
    peers: &TorchPeers,
    script: &str,
    args: Vec<String>,
    rows: &mut [(&mut TrainRow, PeerFormat)],
    peak: f64,
    progress: &mut dyn FnMut(&str),
) {
    let path = match find_peer(script, &peers.dirs) {
        Ok(path) => path,
        Err(e) => {
            progress(&format!("{e:#}"));
            for (row, _) in rows.iter_mut() {
                row.torch = Some(PeerFigure {
                    script: script.into(),
                    outcome: PeerOutcome::Missing {
                        message: format!("{e:#}"),
                    },
                });
            }
            return;
        }
    };
    let mut args = args;
    args.extend([
        "--threads".to_string(),
        candle_core::utils::get_num_threads().to_string(),
        "--seconds".to_string(),
        peers.seconds.to_string(),
        "--warmup".to_string(),
        peers.warmup.to_string(),
    ]);
    progress(&format!(
        "PyTorch: {} {} {}",
        peers.python.display(),
        path.display(),
        args.join(" ")
    ));
    let stdout = run_peer(&peers.python, &path, &args);
    for (row, format) in rows.iter_mut() {
        let reading = stdout
            .as_ref()
            .map_err(|e| anyhow::anyhow!("{e:#}"))
            .and_then(|out| read_figure(&path, out, *format));
        let outcome = match reading {
            Ok(r) => PeerOutcome::Measured {
                samples_per_s: r.samples_per_s,
                step_ms: r.step_ms,
                parameters: r.parameters,
                share_of_peak: row.flops_per_step / (r.step_ms * 1e-3) / (peak * 1e9),
                ratio: row.samples_per_s / r.samples_per_s,
                line: r.line,
            },
            Err(e) => PeerOutcome::Failed {
                message: format!("{e:#}"),
            },
        };
        row.torch = Some(PeerFigure {
            script: path.clone(),
            outcome,
        });
    }
}

/// A row of one of llarva-model's training figures.
fn model_row(
    model: &str,
    shape: String,
    parameters: usize,
    f: &model_bench::TrainingFigure,
) -> TrainRow {
    TrainRow {
        model: model.into(),
        shape,
        parameters,
        batch: f.batch,
        steps: f.steps,
        step_ms: f.step_ms,
        samples_per_s: f.samples_per_s,
        flops_per_step: f.flops_per_step,
        share_of_peak: f.share_of_peak,
        torch: None,
    }
}

/// Runs every measurement of `settings`, calling `progress` with a line before each.
///
/// # Errors
/// When the peers' Python cannot be run or has no torch (checked first), or a measurement of
/// ours fails. A peer that is missing or fails does not stop the run: its row says why
/// ([`TrainBenchReport::check_peers`] turns that into an error).
pub fn run(
    settings: &TrainBenchSettings,
    progress: &mut dyn FnMut(&str),
) -> anyhow::Result<TrainBenchReport> {
    let torch = match &settings.torch {
        Some(peers) => Some(TorchInfo {
            python: peers.python.clone(),
            version: check_python(&peers.python)?,
        }),
        None => None,
    };
    let quick = settings.quick;
    let size = settings.matmul_size;
    progress(&format!("matmul peak ({size} x {size} x {size} f32)"));
    let matmul = model_bench::matmul_peak(size, if quick { 3 } else { 10 })?;
    let peak = matmul.gflops;

    let k = &settings.keyframe;
    let bench = StepBench {
        batch: settings.keyframe_batch,
        warmup: if quick { 1 } else { 2 },
        ..StepBench::new(k.clone(), if quick { 2 } else { 10 })
    };
    progress(&format!(
        "keyframe U-Net, batch {} of {} px frames",
        bench.batch, k.image_size
    ));
    let times = time_training_steps(&bench).context("the keyframe U-Net's step failed")?;
    let mut keyframe = TrainRow {
        model: "keyframe U-Net".into(),
        shape: format!(
            "{} px frames, {} x {} cells, width {}",
            k.image_size,
            k.grid(),
            k.grid(),
            k.width
        ),
        parameters: times.parameters,
        batch: times.batch,
        steps: times.step_ms.len(),
        step_ms: times.median_ms(),
        samples_per_s: times.samples_per_s(),
        flops_per_step: times.flops_per_step,
        share_of_peak: times.flops_per_step / (times.median_ms() * 1e-3) / (peak * 1e9),
        torch: None,
    };
    if let Some(peers) = &settings.torch {
        let format = PeerFormat::KeyframeMedian { batch: bench.batch };
        let args = vec!["--batch".to_string(), bench.batch.to_string()];
        measure_peer(
            peers,
            KEYFRAME_PEER,
            args,
            &mut [(&mut keyframe, format)],
            peak,
            progress,
        );
    }

    let tiny = &settings.tiny;
    progress(&format!(
        "llarva-tiny, whole model and decoder alone ({} positions x {})",
        tiny.train_positions, tiny.train_batch
    ));
    let whole = model_bench::training(tiny, &[Kernels::Layer], peak)?;
    let decoder = model_bench::decoder_training(tiny, &[Kernels::Layer], peak)?;
    let positions = format!("{} positions", tiny.train_positions);
    let mut whole = model_row(
        "llarva-tiny, whole",
        format!("{positions}, {} supervised", whole[0].supervised),
        model_bench::parameters(tiny.seed)?,
        &whole[0],
    );
    let mut decoder = model_row(
        "llarva-tiny, decoder",
        format!(
            "{positions}, {} supervised, no tower",
            decoder[0].supervised
        ),
        model_bench::decoder_parameters(tiny.seed)?,
        &decoder[0],
    );
    if let Some(peers) = &settings.torch {
        let mut rows = [
            (&mut whole, PeerFormat::Labelled("whole model:")),
            (&mut decoder, PeerFormat::Labelled("decoder alone:")),
        ];
        measure_peer(peers, LLARVA_PEER, Vec::new(), &mut rows, peak, progress);
    }

    progress(&format!(
        "llarva-tiny-conv, batch {} of reach_target keyframe examples",
        settings.conv_batch
    ));
    let conv = model_bench::conv_training(tiny, &settings.conv, settings.conv_batch, peak)
        .context("llarva-tiny-conv's step failed")?;
    let l = &conv.layout;
    let mut pointing = model_row(
        "llarva-tiny-conv",
        format!(
            "{} positions ({} image tokens), {} points, {} action",
            l.positions,
            l.image_tokens,
            l.points.len(),
            l.actions.len()
        ),
        conv.parameters,
        &conv.figure,
    );
    if let Some(peers) = &settings.torch {
        let join = |items: Vec<String>, sep: &str| items.join(sep);
        let args = vec![
            format!("--batch={}", settings.conv_batch),
            format!("--prompt={}", l.prompt_tokens),
            format!("--answer={}", l.answer_tokens),
            format!(
                "--points={}",
                join(
                    l.points
                        .iter()
                        .map(|p| format!("{}:{}", p[0], p[1]))
                        .collect(),
                    ","
                )
            ),
            format!(
                "--actions={}",
                join(
                    l.actions
                        .iter()
                        .map(|a| format!("{}:{}:{}", a[0], a[1], a[2]))
                        .collect(),
                    ","
                )
            ),
            format!(
                "--smoothed={}",
                join(l.smoothed.iter().map(usize::to_string).collect(), ",")
            ),
            format!("--action-values={}", l.action_values),
        ];
        let format = PeerFormat::Labelled("llarva-tiny-conv:");
        measure_peer(
            peers,
            CONV_PEER,
            args,
            &mut [(&mut pointing, format)],
            peak,
            progress,
        );
    }

    Ok(TrainBenchReport {
        quick,
        threads: candle_core::utils::get_num_threads(),
        rayon_num_threads: std::env::var("RAYON_NUM_THREADS").ok(),
        candle_num_threads: std::env::var("CANDLE_NUM_THREADS").ok(),
        matmul,
        torch,
        rows: vec![keyframe, whole, decoder, pointing],
        conv,
    })
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;
    use std::path::Path;

    use super::*;

    /// Every model a few times smaller than shipped in every direction.
    fn tiny(torch: Option<TorchPeers>) -> TrainBenchSettings {
        let mut keyframe = KeyframeConfig::new(
            vec!["reach".into(), "target".into()],
            vec!["red".into()],
            [("red".to_string(), [230, 25, 25])].into(),
        );
        keyframe.image_size = 32;
        keyframe.map_size = 16;
        keyframe.width = 8;
        keyframe.keyframes = 2;
        let mut conv = model_bench::llarva_tiny_conv_config().unwrap();
        conv.text_config = LlarvaConfig::llarva_micro(conv.text_config.vocab_size).text_config;
        conv.vision_config.image_size = 32;
        conv.conv_tower = Some(llarva_model::ConvTowerConfig {
            channels: vec![4, 8],
            coordinates: true,
        });
        TrainBenchSettings {
            quick: true,
            matmul_size: 64,
            keyframe,
            keyframe_batch: 2,
            tiny: BenchConfig {
                quick: true,
                train_positions: 170,
                train_batch: 1,
                seed: 0,
            },
            conv,
            conv_batch: 2,
            torch,
        }
    }

    fn write(path: &Path, text: &str) {
        std::fs::write(path, text).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
    }

    #[test]
    fn every_step_runs_at_tiny_sizes_beside_stand_in_peers() -> anyhow::Result<()> {
        // A stand-in for Python: answers the torch check, runs each "peer" as a shell script.
        let dir = tempfile::tempdir()?;
        let python = dir.path().join("python");
        write(
            &python,
            "#!/bin/sh\nif [ \"$1\" = -c ]; then echo 'torch 0.0 (stand-in), 1 threads'; exit 0; fi\nexec /bin/sh \"$@\"\n",
        );
        // The keyframe peer is missing; llarva-tiny's prints nothing readable; the pointing
        // model's prints its figure and the arguments it was given.
        write(
            &dir.path().join(LLARVA_PEER),
            "echo 'hello from the peer'\n",
        );
        write(
            &dir.path().join(CONV_PEER),
            "echo \"llarva-tiny-conv: 7 parameters, 3 steps in 1.0 s, median 250 ms/step (8.00 samples/s), args $*\"\n",
        );
        let peers = TorchPeers {
            python: python.clone(),
            dirs: vec![dir.path().to_path_buf()],
            seconds: 0.1,
            warmup: 0,
        };
        let report = run(&tiny(Some(peers)), &mut |_| {})?;
        assert_eq!(report.rows.len(), 4);
        for row in &report.rows {
            assert!(
                row.samples_per_s > 0.0 && row.flops_per_step > 0.0,
                "{row:?}"
            );
            assert!(row.share_of_peak > 0.0 && row.steps >= 2, "{row:?}");
        }
        let outcome = |i: usize| &report.rows[i].torch.as_ref().unwrap().outcome;
        assert!(matches!(outcome(0), PeerOutcome::Missing { .. }));
        assert!(matches!(outcome(1), PeerOutcome::Failed { message } if message.contains("hello")));
        assert!(matches!(outcome(2), PeerOutcome::Failed { .. }));
        let PeerOutcome::Measured {
            samples_per_s,
            line,
            ..
        } = outcome(3)
        else {
            panic!("{:?}", outcome(3));
        };
        assert_eq!(*samples_per_s, 8.0);
        // The peer was given our sequences' layout and batch.
        let l = &report.conv.layout;
        assert!(
            line.contains(&format!("--prompt={}", l.prompt_tokens)),
            "{line}"
        );
        assert!(
            line.contains("--batch=2") && line.contains("--points="),
            "{line}"
        );
        assert_eq!(
            report.rows[3].ratio(),
            Some(report.rows[3].samples_per_s / 8.0)
        );
        // The table shows every row and the ratio; the run ends in an error naming the
        // peers that did not run.
        let table = report.table();
        assert!(
            table.contains("peer missing") && table.contains("peer failed"),
            "{table}"
        );
        assert!(table.contains("the peer has 7 parameters"), "{table}");
        let err = report.check_peers().unwrap_err().to_string();
        assert!(
            err.contains(KEYFRAME_PEER) && err.contains(LLARVA_PEER),
            "{err}"
        );
        let json = serde_json::to_value(&report)?;
        assert_eq!(json["rows"][3]["torch"]["status"], "measured");
        Ok(())
    }

    #[test]
    fn a_python_that_does_not_run_fails_before_anything_is_measured() {
        let peers = TorchPeers::new(PathBuf::from("/nowhere/python3"), None, true);
        let mut said = Vec::new();
        let err = run(&tiny(Some(peers)), &mut |what| said.push(what.to_string())).unwrap_err();
        assert!(format!("{err:#}").contains("/nowhere/python3"), "{err:#}");
        assert!(said.is_empty(), "{said:?}");
    }

    #[test]
    fn the_shipped_settings_read_the_shipped_keyframe_model() -> anyhow::Result<()> {
        let settings = TrainBenchSettings::shipped(true, None)?;
        assert_eq!(settings.keyframe_batch, 16);
        assert_eq!(settings.conv_batch, 32);
        assert!(settings.keyframe.first_frame);
        Ok(())
    }
}
