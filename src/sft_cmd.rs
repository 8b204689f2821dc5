//! `bevpilot sft-lora ...`: data, base, train, eval and tokens.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Subcommand;

use crate::{parse_name, run_dir, StageArgs, TrainArgs};

#[derive(Subcommand)]
pub enum SftAction {
    /// LoRA fine-tuning of the base model on RUN/sft/data, then evaluation -> RUN/sft (adapter/, merged/, metrics.json).
    Train {
        #[command(flatten)]
        train: TrainArgs,
        /// Base model: an HF model directory or a hub id owner/name (default RUN/base).
        #[arg(long)]
        base: Option<String>,
        /// SFT data directory (default RUN/sft/data).
        #[arg(long)]
        data: Option<PathBuf>,
    },
    /// Maneuver / control-token / reason accuracy, speed and steering MAE, perplexity and latency on a validation split.
    Eval {
        /// HF model directory with tokenizer.json (e.g. RUN/sft/merged).
        #[arg(long)]
        model: PathBuf,
        /// SFT data directory holding val.jsonl.
        #[arg(long)]
        data: PathBuf,
        /// Where metrics.json goes (default: the model directory).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "flex")]
        device: train_bev::DeviceKind,
    },
    /// Mean prompt tokens of every SFT data directory in RUN/sft (full BEV and simplified prompts).
    Tokens {
        #[command(flatten)]
        stage: StageArgs,
        /// Tokenizer (default RUN/base/tokenizer.json).
        #[arg(long)]
        tokenizer: Option<PathBuf>,
    },
    /// Train the built-in tokenizer and base model on RUN/sft/data's text -> RUN/base (an HF model directory).
    Base {
        #[command(flatten)]
        stage: StageArgs,
        /// SFT data directory (default RUN/sft/data).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Output directory (default RUN/base).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Chat-format SFT records (scene prompt -> control-token answer) from RUN/data's driving logs.
    Data {
        #[command(flatten)]
        stage: StageArgs,
        /// Agents from the trained detector in RUN/bev (with tracking) or from the labels.
        #[arg(long, value_enum, default_value = "detector")]
        scenes: sft_lora::scenes::SceneSource,
        /// Prompt: the full BEV scene or the simplified 1-D state.
        #[arg(long, value_parser = parse_name::<sft_lora::prompt::InputMode>, default_value = "bev")]
        input: sft_lora::prompt::InputMode,
        /// Share of episodes held out for validation.
        #[arg(long, default_value_t = 0.1)]
        val_fraction: f64,
        /// Output directory (default RUN/sft/data, RUN/sft/data_simplified for --input simplified).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub fn run(action: SftAction) -> Result<()> {
    match action {
        SftAction::Data {
            stage,
            scenes,
            input,
            val_fraction,
            out,
        } => sft_data(&stage, scenes, input, val_fraction, out),
        SftAction::Base { stage, data, out } => sft_base(&stage, data, out),
        SftAction::Train { train, base, data } => {
            let run = run_dir(train.stage.run.as_deref(), train.stage.preset);
            let ckpt = run.join("sft").join(train_bev::train::CHECKPOINT);
            if train.resume && !ckpt.join("state.json").exists() {
                bail!("--resume: no checkpoint in {}", ckpt.display());
            }
            let opts = sft_lora::stage::StageOptions {
                preset: train.stage.preset,
                run,
                seed: train.stage.seed,
                base,
                data,
                config: train.config.clone(),
                device: train.device,
                fresh: train.fresh,
                threads: train.threads,
                progress: true,
            };
            sft_train(&opts)
        }
        SftAction::Eval {
            model,
            data,
            out,
            device,
        } => {
            let out = out.unwrap_or_else(|| model.clone());
            let m = sft_lora::stage::eval_command(&model, &data, &out, device, true)
                .with_context(|| format!("evaluating {} on {}", model.display(), data.display()))?;
            print!("{}", sft_lora::eval::table(&m));
            println!("metrics: {}", out.join(sft_lora::stage::METRICS).display());
            Ok(())
        }
        SftAction::Tokens { stage, tokenizer } => sft_tokens(&stage, tokenizer),
    }
}

/// The SFT stage with its report.
pub fn sft_train(opts: &sft_lora::stage::StageOptions) -> Result<()> {
    println!(
        "sft-lora train: {} -> {}",
        opts.base
            .clone()
            .unwrap_or_else(|| opts.run.join("base").display().to_string()),
        opts.run.join("sft").display()
    );
    let out = sft_lora::stage::run_stage(opts).context("the SFT stage")?;
    if !out.ran {
        println!("sft-lora train: {} is complete, skipped", out.dir.display());
    }
    let t = &out.metrics.training;
    println!(
        "sft-lora train: {} trainable of {} parameters, {} records, {} steps, {} tokens in {:.1} s ({:.0} tokens/s), final loss {:.4}",
        t.trainable_parameters, t.parameters, t.train_records, t.steps, t.tokens, t.seconds, t.tokens_per_s, t.final_loss
    );
    print!("{}", sft_lora::eval::table(&out.metrics.eval));
    Ok(())
}

fn sft_tokens(stage: &StageArgs, tokenizer: Option<PathBuf>) -> Result<()> {
    let run = run_dir(stage.run.as_deref(), stage.preset);
    let path = tokenizer.unwrap_or_else(|| run.join("base").join("tokenizer.json"));
    let tk = sft_lora::tokenizer::TextTokenizer::load(&path, &sft_lora::control::ControlSpace::default())?;
    println!(
        "{:<40} {:>10} {:>14} {:>14}",
        "data", "records", "prompt tokens", "scene tokens"
    );
    for name in ["data", "data_simplified"] {
        let dir = run.join("sft").join(name);
        if !dir.join(sft_lora::sftdata::VAL).exists() {
            continue;
        }
        let recs = sft_lora::stage::read_records(&dir, sft_lora::sftdata::TRAIN)?;
        let (mut prompt, mut scene) = (0usize, 0usize);
        for r in &recs {
            prompt += sft_lora::sft::prompt_ids(&tk, &r.messages[0].content, &r.messages[1].content)?.len();
            scene += tk.encode(&r.messages[1].content)?.len();
        }
        let n = recs.len().max(1) as f64;
        println!(
            "{:<40} {:>10} {:>14.1} {:>14.1}",
            dir.display(),
            recs.len(),
            prompt as f64 / n,
            scene as f64 / n
        );
    }
    Ok(())
}

pub fn sft_base(stage: &StageArgs, data: Option<PathBuf>, out: Option<PathBuf>) -> Result<()> {
    use sft_lora::sftdata::{SftRecord, TRAIN, VAL};
    let run = run_dir(stage.run.as_deref(), stage.preset);
    let data = data.unwrap_or_else(|| run.join("sft").join("data"));
    let out = out.unwrap_or_else(|| run.join("base"));
    let read = |name: &str| -> Result<Vec<SftRecord>> {
        dataset_gen::dataset::read_jsonl(&data.join(name)).with_context(|| {
            format!(
                "reading SFT records (run `bevpilot sft-lora data --run {}` first)",
                run.display()
            )
        })
    };
    // Finished when its metrics were written after the data it learned from.
    let modified = |p: PathBuf| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let written = ["config.json", "model.safetensors", "tokenizer.json"]
        .iter()
        .all(|f| out.join(f).exists());
    let fresh = matches!(
        (modified(out.join("metrics.json")), modified(data.join("stats.json"))),
        (Some(m), Some(d)) if m >= d
    );
    if written && fresh {
        println!("sft-lora base: {} is complete, skipped", out.display());
        return Ok(());
    }
    let (train, val) = (read(TRAIN)?, read(VAL)?);
    println!(
        "sft-lora base: {} train / {} val records -> {}",
        train.len(),
        val.len(),
        out.display()
    );
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "sft-lora base [{elapsed_precise}] {bar:30} {pos}/{len} steps {msg} (eta {eta})",
        )
        .expect("valid template"),
    );
    let m = sft_lora::base::build_base(
        &train,
        &val,
        stage.preset,
        stage.seed.unwrap_or(0),
        &out,
        &mut |s, n, l| {
            bar.set_length(n as u64);
            bar.set_position(s as u64 + 1);
            bar.set_message(format!("loss {l:.3}"));
        },
    )
    .context("training the base model")?;
    bar.finish_and_clear();
    println!(
        "sft-lora base: {} parameters, vocab {}, {} tokens seen, final loss {:.3}, validation perplexity {:.2}, {:.1} s ({:.0} tokens/s)",
        m.parameters, m.vocab_size, m.tokens_seen, m.final_loss, m.perplexity, m.seconds, m.tokens_per_s
    );
    Ok(())
}

pub fn sft_data(
    stage: &StageArgs,
    scenes: sft_lora::scenes::SceneSource,
    input: sft_lora::prompt::InputMode,
    val_fraction: f64,
    out: Option<PathBuf>,
) -> Result<()> {
    use sft_lora::prompt::InputMode;
    use sft_lora::scenes::SceneSource;
    let start = Instant::now();
    let run = run_dir(stage.run.as_deref(), stage.preset);
    let ds = dataset_gen::Dataset::open(&run.join("data")).with_context(|| {
        format!(
            "reading the driving logs (run `bevpilot dataset-gen --run {}` first)",
            run.display()
        )
    })?;
    let detector = match scenes {
        SceneSource::Detector => Some(train_bev::Detector::load(&run.join("bev")).with_context(|| {
            format!(
                "loading the detector in {} (train it with `bevpilot train-bev`, or use --scenes gt)",
                run.join("bev").display()
            )
        })?),
        SceneSource::Gt => None,
    };
    let opts = sft_lora::sftdata::DataOptions {
        source: scenes,
        input,
        val_fraction,
        seed: stage.seed.unwrap_or(ds.manifest.seed),
        space: sft_lora::control::ControlSpace::default(),
    };
    let dir = out.unwrap_or_else(|| {
        run.join("sft").join(match input {
            InputMode::Bev => "data",
            InputMode::Simplified => "data_simplified",
        })
    });
    let previous: Option<sft_lora::sftdata::DataStats> = std::fs::read(dir.join("stats.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let files = [sft_lora::sftdata::TRAIN, sft_lora::sftdata::VAL]
        .iter()
        .all(|f| dir.join(f).exists());
    if files && previous.is_some_and(|p| p.options == opts) {
        println!("sft-lora data: {} is complete, skipped", dir.display());
        return Ok(());
    }
    let (train, val) = sft_lora::sftdata::build(&ds, detector.as_ref(), &opts).context("building SFT records")?;
    let stats = sft_lora::sftdata::write(&dir, &train, &val, &opts)?;
    println!(
        "sft-lora data: {} train / {} val records ({} / {} episodes), mean prompt {:.0} chars, {:.1} agents per scene -> {} ({:.1} s)",
        stats.train,
        stats.val,
        stats.train_episodes,
        stats.val_episodes,
        stats.mean_prompt_chars,
        stats.mean_agents,
        dir.display(),
        start.elapsed().as_secs_f64()
    );
    let counts = sft_lora::sftdata::maneuver_counts(&train);
    println!("sft-lora data: train maneuvers {counts:?}");
    Ok(())
}
