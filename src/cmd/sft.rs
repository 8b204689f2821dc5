//! `bevpilot sft-lora ...`: data, base, train, eval and tokens.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use bevpilot_core::train::CHECKPOINT;
use sft_lora::stage::{base, data, train};

use crate::cli::{RunArgs, SftAction};

pub fn command(action: SftAction) -> Result<()> {
    match action {
        SftAction::Data {
            run,
            scenes,
            input,
            out,
            train_stride,
            steer_reference,
            steer_fit,
            labels,
            closing_share,
            closing_side_share,
            cleared_share,
            threshold_share,
            passing_share,
            speed_share,
            pass_brake_share,
        } => {
            let opts = data::Options {
                scenes: scenes.into(),
                input: input.into(),
                out,
                train_stride,
                steer_reference: steer_reference.into(),
                steer_fit: steer_fit.into(),
                labels: labels.into(),
                closing_share,
                closing_side_share,
                cleared_share,
                threshold_share,
                passing_share,
                speed_share,
                pass_brake_share,
            };
            super::stage(
                &super::on_engine(data::DataStage::new(super::run_dir(&run), run.preset.into(), opts)),
                false,
            )
        }
        SftAction::Base { run, seed, data, out } => {
            let opts = base::Options { seed, data, out };
            super::stage(
                &base::BaseStage::new(super::run_dir(&run), run.preset.into(), opts),
                false,
            )
        }
        SftAction::Train { train, base, data } => {
            let run = super::run_dir(&train.run);
            let ckpt = run.sft().join(CHECKPOINT);
            if train.resume && !ckpt.join("state.json").exists() {
                bail!("--resume: no checkpoint in {}", ckpt.display());
            }
            let opts = train::Options {
                seed: train.seed,
                base,
                data,
                config: super::overrides(train.config.as_deref())?,
                config_from: train.config.as_ref().map(|p| p.display().to_string()),
                device: train.device.into(),
                threads: train.threads,
            };
            super::stage(&train::TrainStage::new(run, train.run.preset.into(), opts), train.fresh)
        }
        SftAction::Eval {
            model,
            data,
            out,
            device,
        } => {
            let out = out.unwrap_or_else(|| model.clone());
            let m = sft_lora::stage::eval_command(&model, &data, &out, device.into(), true)
                .with_context(|| format!("evaluating {} on {}", model.display(), data.display()))?;
            print!("{}", sft_lora::eval::table(&m));
            println!(
                "metrics: {}; each record's answer: {}",
                out.join(train::METRICS).display(),
                out.join(train::ANSWERS).display()
            );
            Ok(())
        }
        SftAction::Tokens { run, tokenizer } => tokens(&run, tokenizer),
    }
}

/// Mean prompt and scene tokens of every SFT data directory in RUN/sft.
fn tokens(a: &RunArgs, tokenizer: Option<PathBuf>) -> Result<()> {
    let run = super::run_dir(a);
    let tk = match tokenizer {
        Some(path) => {
            let spec = sft_lora::control::ControlSpec::load(&run.sft_data())?;
            sft_lora::tokenizer::TextTokenizer::load(&path, &spec)?
        }
        None => sft_lora::tokenizer::TextTokenizer::from_dir(&run.base())?,
    };
    println!(
        "{:<40} {:>10} {:>14} {:>14}",
        "data", "records", "prompt tokens", "scene tokens"
    );
    for dir in [run.sft_data(), run.sft_data_simplified()] {
        if !dir.join(sft_lora::sftdata::VAL).exists() {
            continue;
        }
        let recs = sft_lora::stage::read_records(&dir, sft_lora::sftdata::TRAIN)?;
        let (mut prompt, mut scene) = (0usize, 0usize);
        for r in &recs {
            prompt += sft_lora::chat::prompt_ids(&tk, &r.messages[0].content, &r.messages[1].content)?.len();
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
