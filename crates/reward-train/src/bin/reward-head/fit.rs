//! `reward-head synth`, `train`, `eval` and `ablate`: everything that runs on cached embeddings
//! (or, for `synth`, makes the data to embed).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use reward_server::head::RewardHead;
use reward_server::trajectory::DEFAULT_FRAMES;
use reward_server::trajectory::distinct_indices;
use reward_train::roboreward::attention::AttentionConfig;
use reward_train::roboreward::cache::{Cache, CachedTrajectory};
use reward_train::roboreward::evaluate::{Figures, Metrics, Prediction, evaluate, metrics, split};
use reward_train::roboreward::stats::mean_and_spread;
use reward_train::roboreward::train::{EpochLoss, Pooling, TrainConfig, Trained, train as fit};
use reward_train::roboreward::{synth as bench, train::TrainError};
use reward_train::snake::plot::{Curve, plot_curves_smoothed};
use serde::Serialize;

use crate::Frames;

/// What `synth` is asked to write.
#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (frames/ and manifest.jsonl)
    #[arg(long, default_value = "runs/roboreward/synth")]
    out: PathBuf,
    /// Trajectories
    #[arg(long, default_value_t = 10_000)]
    count: usize,
    /// Seed of every episode
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Share of trajectories marked "test"
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
    /// Which tasks: today's colours and shapes, or order pairs (the same frames forward and
    /// reversed, which only an order-aware head tells apart)
    #[arg(long, value_enum, default_value_t = bench::Tasks::Standard)]
    tasks: bench::Tasks,
    /// How the order tasks' colour and swing episodes start: painted one colour, or the Snake
    /// environment's own reset (random colours per segment) with a distractor clip per unit
    #[arg(long, value_enum, default_value_t = bench::Start::Painted)]
    start: bench::Start,
    /// Which kinds of order task: colour changes, shapes forming, the tail swinging to one
    /// side of the frame (`color,shape` writes the benchmark as it was before swing existed)
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "color,shape,swing"
    )]
    order_tasks: Vec<bench::OrderTask>,
}

/// Runs `synth`.
pub fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let SynthArgs {
        out,
        count,
        seed,
        test_fraction,
        tasks,
        start,
        order_tasks,
    } = args;
    if !(0.0..1.0).contains(&test_fraction) {
        bail!("--test-fraction {test_fraction} must be in [0, 1)");
    }
    if tasks == bench::Tasks::Standard && start != bench::Start::default() {
        bail!("--start applies to --tasks order (the standard tasks start from the reset already)");
    }
    let order_tasks = bench::OrderTasks::new(&order_tasks)
        .context("--order-tasks needs at least one of color, shape and swing")?;
    if tasks == bench::Tasks::Standard && order_tasks != bench::OrderTasks::default() {
        bail!("--order-tasks applies to --tasks order");
    }
    let bar = ProgressBar::new(count as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} episodes, {per_sec}, eta {eta}")
            .expect("valid template"),
    );
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let started = std::time::Instant::now();
    let spec = bench::Spec {
        count,
        seed,
        test_fraction,
        tasks,
        start,
        order_tasks,
    };
    let summary = bench::write(&out, &spec, threads, &|| bar.inc(1))
        .with_context(|| format!("cannot write the benchmark under {}", out.display()))?;
    bar.finish_and_clear();
    println!(
        "wrote {} trajectories ({} test, {} successes, mean reward {:.3}) in {:.1} s: {}",
        summary.trajectories,
        summary.test,
        summary.successes,
        summary.mean_reward,
        started.elapsed().as_secs_f64(),
        summary.manifest.display()
    );
    Ok(())
}

/// Training settings shared by `train` and `ablate`; their defaults are
/// [`TrainConfig::default`]'s, which work from a few hundred trajectories up.
#[derive(Args, Debug, Clone)]
pub struct FitArgs {
    /// The RoboReward study's settings: lr 5e-5, 25 epochs, no weight decay, no validation
    /// split or early stopping. They need thousands of trajectories
    #[arg(long, conflicts_with_all = ["epochs", "lr", "weight_decay", "validation_fraction", "patience"])]
    study: bool,
    /// Most passes over the training set (early stopping may end sooner)
    #[arg(long, default_value_t = TrainConfig::default().epochs)]
    epochs: usize,
    /// Trajectories per step
    #[arg(long, default_value_t = TrainConfig::default().batch_size)]
    batch_size: usize,
    /// Adam's learning rate (the study's is 5e-5)
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    lr: f64,
    /// Decoupled (AdamW) weight decay
    #[arg(long, default_value_t = TrainConfig::default().weight_decay)]
    weight_decay: f64,
    /// Share of the training trajectories held back to pick the best epoch and stop early
    /// (0: fit them all, keep the last epoch)
    #[arg(long, default_value_t = TrainConfig::default().validation_fraction, value_parser = parse_fraction)]
    validation_fraction: f64,
    /// Stop after this many epochs without a better validation loss (0: never stop early)
    #[arg(long, default_value_t = TrainConfig::default().patience)]
    patience: usize,
    /// Hidden width of the MLP
    #[arg(long, default_value_t = TrainConfig::default().hidden)]
    hidden: usize,
    /// Width of the attention block (with --pooling attention)
    #[arg(long, default_value_t = 64)]
    attention_width: usize,
    /// Attention heads (dividing the width)
    #[arg(long, default_value_t = 4)]
    attention_heads: usize,
    /// Transformer layers of the attention block
    #[arg(long, default_value_t = 1)]
    attention_layers: usize,
}

/// How a head pools its frames, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoolingArg {
    /// The normalised mean of the frames (order-blind; the study's)
    Mean,
    /// A small transformer over the frames in time order, with learned positions
    Attention,
}

impl PoolingArg {
    /// Its name in reports and head files.
    fn name(self) -> &'static str {
        match self {
            PoolingArg::Mean => "mean",
            PoolingArg::Attention => "attention",
        }
    }
}

/// Parses a share in [0, 1).
fn parse_fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(f) if (0.0..1.0).contains(&f) => Ok(f),
        _ => Err(format!("{s:?} is not a fraction in [0, 1)")),
    }
}

impl FitArgs {
    /// The settings with mean pooling.
    fn config(&self, seed: u64) -> TrainConfig {
        if self.study {
            return TrainConfig {
                batch_size: self.batch_size,
                hidden: self.hidden,
                seed,
                ..TrainConfig::study()
            };
        }
        TrainConfig {
            epochs: self.epochs,
            batch_size: self.batch_size,
            lr: self.lr,
            weight_decay: self.weight_decay,
            hidden: self.hidden,
            validation_fraction: self.validation_fraction,
            patience: self.patience,
            seed,
            pooling: Pooling::Mean,
        }
    }

    /// The settings for `pooling` over `cache` with `n` frames: an attention block reads `n`
    /// positions, or with every frame (0) as many as the longest trajectory has.
    fn config_for(&self, seed: u64, pooling: PoolingArg, cache: &Cache, n: usize) -> TrainConfig {
        let pooling = match pooling {
            PoolingArg::Mean => Pooling::Mean,
            PoolingArg::Attention => Pooling::Attention(AttentionConfig {
                width: self.attention_width,
                heads: self.attention_heads,
                layers: self.attention_layers,
                positions: positions(cache, n),
                embedding_dim: cache.meta.embedding_dim,
            }),
        };
        TrainConfig {
            pooling,
            ..self.config(seed)
        }
    }

    /// What the settings are called in reports.
    fn recipe(&self) -> &'static str {
        if self.study { "study" } else { "default" }
    }
}

/// `reward-head train` arguments.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The embedding cache (from `reward-head embed`)
    cache: PathBuf,
    /// Output folder: head.safetensors, loss_curve.png, report.json
    #[arg(long)]
    out: PathBuf,
    /// Frames per trajectory (default: the cache's, or 8 when it kept all)
    #[arg(long)]
    frames: Option<Frames>,
    /// Seed of the weights, the shuffling and (without a manifest split) the 80:20 split
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// How the frames are pooled: their mean, or attention over them in time order
    #[arg(long, value_enum, default_value_t = PoolingArg::Mean)]
    pooling: PoolingArg,
    #[command(flatten)]
    fit: FitArgs,
}

/// The trajectories `reward-head eval` scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalSplit {
    /// The held-out split
    Test,
    /// The training split
    Train,
    /// Every trajectory
    All,
}

impl EvalSplit {
    /// Its name on the command line.
    fn name(self) -> &'static str {
        match self {
            EvalSplit::Test => "test",
            EvalSplit::Train => "train",
            EvalSplit::All => "all",
        }
    }

    /// How warnings call these trajectories.
    fn describe(self) -> &'static str {
        match self {
            EvalSplit::Test => "held-out",
            EvalSplit::Train => "training",
            EvalSplit::All => "evaluated",
        }
    }
}

/// `reward-head eval` arguments.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The embedding cache
    cache: PathBuf,
    /// The head file
    #[arg(long)]
    head: PathBuf,
    /// Frames per trajectory (default: the head's)
    #[arg(long)]
    frames: Option<Frames>,
    /// Which trajectories
    #[arg(long, value_enum, default_value_t = EvalSplit::Test)]
    split: EvalSplit,
    /// Write each trajectory's prediction here (JSONL)
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Write the figures here (JSON)
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also give the figures of each task (`meta.task` of the synthetic benchmark's lines), read
    /// from the manifest the cache was embedded from
    #[arg(long)]
    by_task: bool,
}

/// `reward-head ablate` arguments.
#[derive(Args, Debug)]
pub struct AblateArgs {
    /// The embedding cache (embedded with --frames all)
    cache: PathBuf,
    /// Frame counts to compare
    #[arg(long, value_delimiter = ',', default_value = "4,8,all")]
    frames: Vec<Frames>,
    /// Seeds of each setting
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    /// Poolings to compare (mean, attention)
    #[arg(long, value_enum, value_delimiter = ',', default_value = "mean")]
    pooling: Vec<PoolingArg>,
    /// Output folder: ablation.md, ablation.json, loss_curves.png and every head
    #[arg(long, default_value = "runs/roboreward/ablation")]
    out: PathBuf,
    /// Also give the held-out figures of each task (`meta.task` of the synthetic benchmark's
    /// lines), read from the manifest the cache was embedded from
    #[arg(long)]
    by_task: bool,
    #[command(flatten)]
    fit: FitArgs,
}

fn default_frames(cache: &Cache) -> usize {
    match cache.meta.frames {
        0 => DEFAULT_FRAMES,
        n => n,
    }
}

/// Tokens an attention head reads with `n` frames: `n`, or for every frame (0) the longest
/// trajectory's count (shorter ones repeat frames, as the server's sampling does).
fn positions(cache: &Cache, n: usize) -> usize {
    match n {
        0 => cache
            .trajectories
            .iter()
            .map(|t| t.record.total_frames)
            .max()
            .unwrap_or(1)
            .max(1),
        n => n,
    }
}

/// Training rows and rewards of `items` with `n` frames: the mean-pooled features, or the
/// attention block's input ([`reward_server::attention::input`], as the served head builds it).
fn design(
    items: &[&CachedTrajectory],
    n: usize,
    pooling: &Pooling,
) -> anyhow::Result<(Vec<Vec<f32>>, Vec<f32>)> {
    let x = items
        .iter()
        .map(|t| match pooling {
            Pooling::Mean => t.features(n),
            Pooling::Attention(c) => t.sampled(n).map(|frames| {
                reward_server::attention::input(&frames, &t.instruction, c.positions)
                    .expect("a trajectory has frames")
            }),
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((x, items.iter().map(|t| t.record.reward).collect()))
}

/// The task of each manifest line that names one (`meta.task`, as the synthetic benchmark
/// writes), by 1-based line, read from the manifest `cache` was embedded from. That path is as
/// `embed` was given it, so this runs where `embed` ran; the file must be unchanged since.
fn manifest_tasks(cache: &Cache) -> anyhow::Result<HashMap<usize, String>> {
    let path = Path::new(&cache.meta.manifest);
    let bytes = std::fs::read(path).with_context(|| {
        format!(
            "--by-task reads the manifest the cache was embedded from, {}",
            path.display()
        )
    })?;
    if reward_server::head::hex_sha256(&bytes) != cache.meta.manifest_sha256 {
        bail!(
            "{} changed since the cache was embedded from it: its SHA-256 is not the cache's",
            path.display()
        );
    }
    let mut tasks = HashMap::new();
    for (i, line) in String::from_utf8_lossy(&bytes).lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}:{}", path.display(), i + 1))?;
        if let Some(task) = v["meta"]["task"].as_str() {
            tasks.insert(i + 1, task.to_string());
        }
    }
    if tasks.is_empty() {
        bail!("--by-task: no line of {} names a meta.task", path.display());
    }
    Ok(tasks)
}

/// The figures of each task's trajectories among `items`, whose predictions are `predictions`
/// (in the same order), tasks sorted by name; trajectories without a task are left out.
fn by_task(
    head: &RewardHead,
    items: &[&CachedTrajectory],
    predictions: &[Prediction],
    tasks: &HashMap<usize, String>,
) -> Figures {
    let mut names: Vec<&String> = items
        .iter()
        .filter_map(|t| tasks.get(&t.record.line))
        .collect();
    names.sort_unstable();
    names.dedup();
    names
        .into_iter()
        .map(|name| {
            let (sub, preds): (Vec<&CachedTrajectory>, Vec<Prediction>) = items
                .iter()
                .zip(predictions)
                .filter(|(t, _)| tasks.get(&t.record.line) == Some(name))
                .map(|(t, p)| (*t, p.clone()))
                .unzip();
            (name.clone(), metrics(head, &sub, &preds))
        })
        .collect()
}

/// One trained and evaluated head.
struct Run {
    trained: Trained,
    figures: Vec<(String, Metrics)>,
    /// Held-out figures by task, when asked for.
    by_task: Figures,
    train_n: usize,
    test_n: usize,
}

fn train_one(
    cache: &Cache,
    n: usize,
    seed: u64,
    pooling: PoolingArg,
    fit_args: &FitArgs,
    tasks: Option<&HashMap<usize, String>>,
    mut on_epoch: impl FnMut(&EpochLoss),
) -> anyhow::Result<Run> {
    let (train_idx, test_idx) = split(&cache.trajectories, seed);
    if test_idx.is_empty() {
        bail!("no held-out trajectories: the cache needs at least 5 trajectories or a test split");
    }
    let pick = |idx: &[usize]| -> Vec<&CachedTrajectory> {
        idx.iter().map(|&i| &cache.trajectories[i]).collect()
    };
    let (train_items, test_items) = (pick(&train_idx), pick(&test_idx));
    let config = fit_args.config_for(seed, pooling, cache, n);
    let (tx, ty) = design(&train_items, n, &config.pooling)?;
    let (ex, ey) = design(&test_items, n, &config.pooling)?;
    let mut trained = fit(&tx, &ty, &ex, &ey, &config, &mut on_epoch).map_err(|e| match e {
        TrainError::Data(m) => anyhow::anyhow!("{m}"),
        other => anyhow::Error::new(other),
    })?;
    let meta = &mut trained.head.meta;
    meta.num_frames = n;
    meta.clip_fingerprint = cache.meta.clip_fingerprint.clone();
    meta.extra = HashMap::from([
        ("trained_on".to_string(), cache.meta.manifest.clone()),
        (
            "manifest_sha256".to_string(),
            cache.meta.manifest_sha256.clone(),
        ),
        ("seed".to_string(), seed.to_string()),
        ("recipe".to_string(), fit_args.recipe().to_string()),
        ("epochs".to_string(), config.epochs.to_string()),
        ("best_epoch".to_string(), trained.best_epoch.to_string()),
        ("lr".to_string(), config.lr.to_string()),
        ("weight_decay".to_string(), config.weight_decay.to_string()),
        ("batch_size".to_string(), config.batch_size.to_string()),
        (
            "validation_fraction".to_string(),
            config.validation_fraction.to_string(),
        ),
        ("patience".to_string(), config.patience.to_string()),
        (
            "train_trajectories".to_string(),
            train_idx.len().to_string(),
        ),
    ]);
    let (figures, predictions) = evaluate(&trained.head, &test_items, n)?;
    let by_task = tasks.map_or_else(Vec::new, |t| {
        by_task(&trained.head, &test_items, &predictions, t)
    });
    Ok(Run {
        trained,
        figures,
        by_task,
        train_n: train_idx.len(),
        test_n: test_idx.len(),
    })
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

fn print_figures(figures: &[(String, Metrics)]) {
    println!(
        "{:<12} {:>6} {:>10} {:>8} {:>9} {:>7} {:>14} {:>13}",
        "dataset", "n", "MSE(norm)", "RMSE", "Pearson", "AUROC", "zero-shot r", "zero-shot AUC"
    );
    for (name, m) in figures {
        println!(
            "{:<12} {:>6} {:>10.4} {:>8.4} {:>9} {:>7} {:>14} {:>13}",
            name,
            m.n,
            m.mse_normalized,
            m.rmse,
            fmt_opt(m.pearson),
            fmt_opt(m.auroc),
            fmt_opt(m.zero_shot_pearson),
            fmt_opt(m.zero_shot_auroc)
        );
    }
}

#[derive(Serialize)]
struct TrainReport<'a> {
    cache: String,
    manifest: &'a str,
    num_frames: usize,
    pooling: &'static str,
    parameters: usize,
    seed: u64,
    recipe: &'static str,
    config: TrainConfig,
    train_trajectories: usize,
    fitted_trajectories: usize,
    validation_trajectories: usize,
    test_trajectories: usize,
    best_epoch: usize,
    seconds: f64,
    epochs: &'a [EpochLoss],
    test: HashMap<&'a str, &'a Metrics>,
    /// Whether the head's held-out Pearson r is at least the zero-shot baseline's (none when
    /// either is undefined).
    beats_zero_shot: Option<bool>,
    warnings: Vec<String>,
    head_sha256: String,
}

/// Whether a head with these held-out figures beats the zero-shot baseline, and if not, why
/// the user should not use it.
fn zero_shot_check(m: &Metrics, which: &str, study: bool) -> (Option<bool>, Option<String>) {
    let hint = if study {
        "the study's settings (--study) need thousands of trajectories; try without --study"
    } else {
        "with this few trajectories, try other --lr, --weight-decay or --hidden values, or embed more"
    };
    match (m.pearson, m.zero_shot_pearson) {
        (Some(p), Some(z)) if p >= z => (Some(true), None),
        (Some(p), Some(z)) => (
            Some(false),
            Some(format!(
                "the trained head is WORSE than zero-shot CLIP on the {} {which} trajectories: \
                 Pearson r {p:.3}, against {z:.3} for the plain cosine of frames and instruction, \
                 which needs no training; {hint}",
                m.n
            )),
        ),
        (None, _) => (
            None,
            Some(format!(
                "the trained head's predictions are constant on the {} {which} trajectories \
                 (no Pearson r); {hint}",
                m.n
            )),
        ),
        (Some(_), None) => (None, None),
    }
}

/// Prints a warning so that it stands out at the end of a long log.
fn shout(warning: &str) {
    eprintln!("\nWARNING: {warning}\n");
}

fn loss_curves(path: &Path, title: &str, curves: Vec<Curve>) -> anyhow::Result<()> {
    plot_curves_smoothed(path, title, "epoch", "MSE (z-scored rewards)", &curves, 1)?;
    Ok(())
}

/// Runs `train`.
pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let cache = Cache::open(&args.cache)?;
    let n = args.frames.map_or(default_frames(&cache), |f| f.0);
    let config = args.fit.config_for(args.seed, args.pooling, &cache, n);
    println!(
        "training on {} trajectories of {} with {} frames each, {} pooling ({} settings)",
        cache.trajectories.len(),
        args.cache.display(),
        Frames(n),
        args.pooling.name(),
        args.fit.recipe()
    );
    let epochs = config.epochs;
    let run = train_one(&cache, n, args.seed, args.pooling, &args.fit, None, |e| {
        if e.validation.is_nan() {
            println!(
                "epoch {:>3}/{epochs}  train loss {:.4}  held-out loss {:.4}",
                e.epoch, e.train, e.eval
            );
        } else {
            println!(
                "epoch {:>3}/{epochs}  train loss {:.4}  validation loss {:.4}  held-out loss {:.4}",
                e.epoch, e.train, e.validation, e.eval
            );
        }
    })?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let head_path = args.out.join("head.safetensors");
    run.trained.head.save(&head_path)?;
    let (_, sha) = RewardHead::load(&head_path)?;
    let e = &run.trained.epochs;
    let curve = |label: &str, y: fn(&EpochLoss) -> f64| Curve {
        label: label.into(),
        points: e.iter().map(|e| (e.epoch as f64, y(e))).collect(),
    };
    let mut curves = vec![curve("train", |e| e.train)];
    if run.trained.validated > 0 {
        curves.push(curve("validation", |e| e.validation));
    }
    curves.push(curve("held out", |e| e.eval));
    loss_curves(
        &args.out.join("loss_curve.png"),
        &format!(
            "reward head, {} frames, {} pooling, seed {}",
            Frames(n),
            args.pooling.name(),
            args.seed
        ),
        curves,
    )?;
    let (beats_zero_shot, warning) = zero_shot_check(&run.figures[0].1, "held-out", args.fit.study);
    let report = TrainReport {
        cache: args.cache.display().to_string(),
        manifest: &cache.meta.manifest,
        num_frames: n,
        pooling: args.pooling.name(),
        parameters: parameters(&run.trained.head),
        seed: args.seed,
        recipe: args.fit.recipe(),
        config,
        train_trajectories: run.train_n,
        fitted_trajectories: run.trained.fitted,
        validation_trajectories: run.trained.validated,
        test_trajectories: run.test_n,
        best_epoch: run.trained.best_epoch,
        seconds: run.trained.seconds,
        epochs: e,
        test: run.figures.iter().map(|(k, m)| (k.as_str(), m)).collect(),
        beats_zero_shot,
        warnings: warning.iter().cloned().collect(),
        head_sha256: sha,
    };
    reward_server::atomic_file::write(
        &args.out.join("report.json"),
        &serde_json::to_vec_pretty(&report)?,
    )?;
    let kept = if run.trained.validated > 0 {
        format!(
            "; kept epoch {} of {}, the best on {} validation trajectories",
            run.trained.best_epoch,
            e.len(),
            run.trained.validated
        )
    } else {
        String::new()
    };
    println!(
        "trained {} weights in {:.2} s ({} fitted, {} held out{kept}); held-out figures:",
        parameters(&run.trained.head),
        run.trained.seconds,
        run.trained.fitted,
        run.test_n
    );
    print_figures(&run.figures);
    println!("wrote {}", head_path.display());
    if let Some(w) = &warning {
        shout(w);
    }
    Ok(())
}

/// Weights in a head: its MLP and, with attention pooling, its attention block.
fn parameters(head: &RewardHead) -> usize {
    let attention = match &head.pooling {
        reward_server::head::Pooling::Mean => 0,
        reward_server::head::Pooling::Attention(a) => a.parameter_count(),
    };
    head.w1.len() + head.b1.len() + head.w2.len() + 1 + attention
}

/// Runs `eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let cache = Cache::open(&args.cache)?;
    let (head, _) = RewardHead::load(&args.head)?;
    head.check_model(
        &args.head,
        &cache.meta.clip_fingerprint,
        cache.meta.embedding_dim,
    )
    .context("the head and the cache come from different CLIPs")?;
    let n = args.frames.map_or(head.meta.num_frames, |f| f.0);
    let seed: u64 = head
        .meta
        .extra
        .get("seed")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let (train_idx, test_idx) = split(&cache.trajectories, seed);
    let idx: Vec<usize> = match args.split {
        EvalSplit::Test => test_idx,
        EvalSplit::Train => train_idx,
        EvalSplit::All => (0..cache.trajectories.len()).collect(),
    };
    let items: Vec<&CachedTrajectory> = idx.iter().map(|&i| &cache.trajectories[i]).collect();
    if items.is_empty() {
        bail!("the {} split has no trajectories", args.split.name());
    }
    let (mut figures, predictions) = evaluate(&head, &items, n)?;
    if args.by_task {
        figures.extend(by_task(
            &head,
            &items,
            &predictions,
            &manifest_tasks(&cache)?,
        ));
    }
    println!(
        "{} trajectories ({} split), {} frames each:",
        items.len(),
        args.split.name(),
        Frames(n)
    );
    print_figures(&figures);
    let study = head.meta.extra.get("recipe").is_some_and(|r| r == "study");
    if let (_, Some(w)) = zero_shot_check(&figures[0].1, args.split.describe(), study) {
        shout(&w);
    }
    if let Some(path) = &args.predictions {
        reward_server::atomic_file::write_with(path, |w| {
            for p in &predictions {
                writeln!(w, "{}", serde_json::to_string::<Prediction>(p)?)?;
            }
            Ok(())
        })?;
    }
    if let Some(path) = &args.json {
        let map: HashMap<&str, &Metrics> = figures.iter().map(|(k, m)| (k.as_str(), m)).collect();
        reward_server::atomic_file::write(path, &serde_json::to_vec_pretty(&map)?)?;
    }
    Ok(())
}

#[derive(Serialize)]
struct AblationRow {
    frames: String,
    pooling: &'static str,
    parameters: usize,
    seeds: Vec<u64>,
    pearson: (f64, f64),
    mse_normalized: (f64, f64),
    rmse: (f64, f64),
    auroc: Option<(f64, f64)>,
    zero_shot_pearson: (f64, f64),
    train_seconds: (f64, f64),
    test_trajectories: usize,
    images_to_embed: usize,
    /// Held-out figures by task (with `--by-task`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    by_task: Vec<TaskRow>,
}

/// One task's held-out figures in an ablation row, over its seeds.
#[derive(Serialize)]
struct TaskRow {
    task: String,
    test_trajectories: usize,
    pearson: (f64, f64),
    mse_normalized: (f64, f64),
    auroc: Option<(f64, f64)>,
}

/// Runs `ablate`.
pub fn ablate(args: AblateArgs) -> anyhow::Result<()> {
    let cache = Cache::open(&args.cache)?;
    if args.seeds.is_empty() || args.frames.is_empty() || args.pooling.is_empty() {
        bail!("--frames, --seeds and --pooling need at least one value each");
    }
    let tasks = args.by_task.then(|| manifest_tasks(&cache)).transpose()?;
    std::fs::create_dir_all(&args.out)?;
    let settings: Vec<(PoolingArg, usize)> = args
        .pooling
        .iter()
        .flat_map(|&p| args.frames.iter().map(move |f| (p, f.0)))
        .collect();
    let bar = ProgressBar::new((settings.len() * args.seeds.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} heads, eta {eta} {msg}")
            .expect("valid template"),
    );
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    for &(pooling, n) in &settings {
        let mut figures: Vec<Metrics> = Vec::new();
        let mut task_figures: Vec<Figures> = Vec::new();
        let mut seconds = Vec::new();
        let mut test_n = 0;
        let mut weights = 0;
        for &seed in &args.seeds {
            bar.set_message(format!(
                "{} frames, {} pooling, seed {seed}",
                Frames(n),
                pooling.name()
            ));
            let run = train_one(&cache, n, seed, pooling, &args.fit, tasks.as_ref(), |_| {})?;
            // Mean-pooled heads keep the folder names they had before attention existed.
            let dir = match pooling {
                PoolingArg::Mean => args.out.join(format!("frames-{}-seed-{seed}", Frames(n))),
                PoolingArg::Attention => args
                    .out
                    .join(format!("frames-{}-attention-seed-{seed}", Frames(n))),
            };
            run.trained.head.save(&dir.join("head.safetensors"))?;
            weights = parameters(&run.trained.head);
            if seed == args.seeds[0] {
                curves.push(Curve {
                    label: format!("{} frames, {} (held out)", Frames(n), pooling.name()),
                    points: run
                        .trained
                        .epochs
                        .iter()
                        .map(|e| (e.epoch as f64, e.eval))
                        .collect(),
                });
            }
            seconds.push(run.trained.seconds);
            test_n = run.test_n;
            figures.push(run.figures[0].1.clone());
            task_figures.push(run.by_task);
            bar.inc(1);
        }
        let stat = |f: &dyn Fn(&Metrics) -> f64| {
            mean_and_spread(&figures.iter().map(f).collect::<Vec<_>>())
        };
        let aurocs: Option<Vec<f64>> = figures.iter().map(|m| m.auroc).collect();
        // Every seed holds out the same trajectories (the manifest's split) or a share of its
        // own, so a task's figures are averaged over the seeds that have it.
        let by_task = task_figures
            .first()
            .map(|f| f.iter().map(|(t, _)| t.clone()).collect::<Vec<_>>())
            .unwrap_or_default()
            .into_iter()
            .map(|task| {
                let per_seed: Vec<&Metrics> = task_figures
                    .iter()
                    .filter_map(|f| f.iter().find(|(t, _)| *t == task).map(|(_, m)| m))
                    .collect();
                let stat = |f: &dyn Fn(&Metrics) -> f64| {
                    mean_and_spread(&per_seed.iter().map(|m| f(m)).collect::<Vec<_>>())
                };
                let aurocs: Option<Vec<f64>> = per_seed.iter().map(|m| m.auroc).collect();
                TaskRow {
                    test_trajectories: per_seed[0].n,
                    pearson: stat(&|m| m.pearson.unwrap_or(f64::NAN)),
                    mse_normalized: stat(&|m| m.mse_normalized),
                    auroc: aurocs.map(|a| mean_and_spread(&a)),
                    task,
                }
            })
            .collect();
        rows.push(AblationRow {
            frames: Frames(n).to_string(),
            pooling: pooling.name(),
            parameters: weights,
            seeds: args.seeds.clone(),
            pearson: stat(&|m| m.pearson.unwrap_or(f64::NAN)),
            mse_normalized: stat(&|m| m.mse_normalized),
            rmse: stat(&|m| m.rmse),
            auroc: aurocs.map(|a| mean_and_spread(&a)),
            zero_shot_pearson: stat(&|m| m.zero_shot_pearson.unwrap_or(f64::NAN)),
            train_seconds: mean_and_spread(&seconds),
            test_trajectories: test_n,
            images_to_embed: cache
                .trajectories
                .iter()
                .map(|t| distinct_indices(t.record.total_frames, n).len())
                .sum(),
            by_task,
        });
    }
    bar.finish_and_clear();
    let pm = |(m, s): (f64, f64)| format!("{m:.3} ± {s:.3}");
    let pm_time = |(m, s): (f64, f64)| format!("{m:.2} ± {s:.2}");
    let c = args.fit.config(args.seeds[0]);
    let stopping = if c.validation_fraction > 0.0 {
        format!(
            ", weight decay {}, the best epoch on a {:.0}% validation split (patience {})",
            c.weight_decay,
            100.0 * c.validation_fraction,
            c.patience
        )
    } else {
        format!(", weight decay {}", c.weight_decay)
    };
    let mut md = format!(
        "Held-out figures ({} test trajectories), mean ± standard deviation over seeds {:?}; \
         {} settings: at most {} epochs, batch {}, lr {}{stopping}.\n\n\
         | frames | pooling | weights | Pearson r | MSE (z-scored) | RMSE | AUROC (success) | zero-shot CLIP r | training time (s) | images to embed |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        rows.first().map_or(0, |r| r.test_trajectories),
        args.seeds,
        args.fit.recipe(),
        c.epochs,
        c.batch_size,
        c.lr
    );
    for r in &rows {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.frames,
            r.pooling,
            r.parameters,
            pm(r.pearson),
            pm(r.mse_normalized),
            pm(r.rmse),
            r.auroc.map_or("-".into(), pm),
            pm(r.zero_shot_pearson),
            pm_time(r.train_seconds),
            r.images_to_embed
        ));
    }
    if rows.iter().any(|r| !r.by_task.is_empty()) {
        md.push_str(
            "\nBy task (held out):\n\n\
             | task | frames | pooling | held out | Pearson r | AUROC (success) | MSE (z-scored) |\n\
             |---|---|---|---|---|---|---|\n",
        );
        let mut names: Vec<&str> = rows
            .iter()
            .flat_map(|r| r.by_task.iter().map(|t| t.task.as_str()))
            .collect();
        names.sort_unstable();
        names.dedup();
        for name in names {
            for (r, t) in rows
                .iter()
                .flat_map(|r| r.by_task.iter().map(move |t| (r, t)))
                .filter(|(_, t)| t.task == name)
            {
                md.push_str(&format!(
                    "| {} | {} | {} | {} | {} | {} | {} |\n",
                    t.task,
                    r.frames,
                    r.pooling,
                    t.test_trajectories,
                    pm(t.pearson),
                    t.auroc.map_or("-".into(), pm),
                    pm(t.mse_normalized)
                ));
            }
        }
    }
    let worse: Vec<String> = rows
        .iter()
        .filter(|r| r.pearson.0 < r.zero_shot_pearson.0 || r.pearson.0.is_nan())
        .map(|r| format!("{} ({})", r.frames, r.pooling))
        .collect();
    let warning = (!worse.is_empty()).then(|| {
        format!(
            "with {} frames the trained heads are WORSE than zero-shot CLIP on average: \
             their mean Pearson r is below the zero-shot baseline's",
            worse.join(", ")
        )
    });
    if let Some(w) = &warning {
        md.push_str(&format!("\n**Warning**: {w}.\n"));
    }
    print!("{md}");
    if let Some(w) = &warning {
        shout(w);
    }
    reward_server::atomic_file::write(&args.out.join("ablation.md"), md.as_bytes())?;
    reward_server::atomic_file::write(
        &args.out.join("ablation.json"),
        &serde_json::to_vec_pretty(&rows)?,
    )?;
    loss_curves(
        &args.out.join("loss_curves.png"),
        &format!(
            "held-out loss by frames per trajectory and pooling, seed {}",
            args.seeds[0]
        ),
        curves,
    )?;
    println!("wrote {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figures(pearson: Option<f64>, zero_shot: Option<f64>) -> Metrics {
        Metrics {
            n: 53,
            mse_normalized: 1.0,
            rmse: 0.4,
            pearson,
            auroc: None,
            zero_shot_pearson: zero_shot,
            zero_shot_auroc: None,
        }
    }

    #[test]
    fn a_head_below_the_zero_shot_baseline_is_named() {
        let (beats, warning) =
            zero_shot_check(&figures(Some(-0.046), Some(0.627)), "held-out", true);
        assert_eq!(beats, Some(false));
        let w = warning.unwrap();
        assert!(
            w.contains("WORSE than zero-shot CLIP on the 53 held-out"),
            "{w}"
        );
        assert!(
            w.contains("-0.046") && w.contains("0.627") && w.contains("--study"),
            "{w}"
        );
        assert_eq!(
            zero_shot_check(&figures(Some(0.85), Some(0.57)), "held-out", false),
            (Some(true), None)
        );
        let (beats, warning) = zero_shot_check(&figures(None, Some(0.5)), "training", false);
        assert_eq!(beats, None);
        assert!(
            warning
                .unwrap()
                .contains("constant on the 53 training trajectories")
        );
        assert_eq!(
            zero_shot_check(&figures(Some(0.2), None), "held-out", false),
            (None, None)
        );
    }

    #[test]
    fn the_study_flag_gives_the_study_settings() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            fit: FitArgs,
        }
        let study = Cli::parse_from(["x", "--study"]).fit;
        assert_eq!(
            study.config(4),
            TrainConfig {
                seed: 4,
                ..TrainConfig::study()
            }
        );
        let plain = Cli::parse_from(["x"]).fit;
        assert_eq!(plain.config(1), TrainConfig::default());
        assert!(Cli::try_parse_from(["x", "--study", "--lr", "1e-3"]).is_err());
        assert!(Cli::try_parse_from(["x", "--validation-fraction", "1"]).is_err());
    }
}
