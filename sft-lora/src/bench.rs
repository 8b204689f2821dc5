//! Training-step throughput of the SFT loop (`bevpilot bench sft`): the
//! same batches through forward, backward and an AdamW step with the
//! output head at every position (the logits of the prompt computed and
//! then dropped) and at the positions the loss scores only
//! (`CausalLm::forward_at`, what `train` runs). The two alternate batch by
//! batch, so the machine's drift touches both alike.

use std::path::Path;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::activation::log_softmax;
use burn::tensor::Device;

use crate::chat::{encode_with, Encoded};
use crate::error::{Error, Result};
use crate::llm::CausalLm;
use crate::sft::{batch, sft_loss, Batch};
use crate::sftdata::SftRecord;
use crate::tokenizer::{TextTokenizer, PAD};
use crate::train::{batches, with_adapters, SftConfig};

/// Where the output head runs in a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Head {
    /// Every position of the batch, normalised there, the scored rows
    /// picked afterwards (the loss before it took the scored rows only).
    Everywhere,
    /// The scored rows only.
    Scored,
}

/// One way's totals over the timed steps.
#[derive(Debug, Clone, PartialEq)]
pub struct StepTiming {
    pub head: Head,
    pub steps: usize,
    /// Tokens in the batches (padding excluded).
    pub tokens: usize,
    pub seconds: f64,
}

impl StepTiming {
    pub fn ms_per_step(&self) -> f64 {
        1e3 * self.seconds / self.steps.max(1) as f64
    }

    pub fn tokens_per_s(&self) -> f64 {
        self.tokens as f64 / self.seconds.max(1e-12)
    }
}

fn logits(model: &CausalLm, b: &Batch, head: Head) -> burn::tensor::Tensor<2> {
    match head {
        // Normalised at every position as the loss did before it took the
        // scored rows only; log-probabilities pass its own log-softmax unchanged.
        Head::Everywhere => b.scored(log_softmax(model.forward(b.input.clone(), None), 2)),
        Head::Scored => model.forward_at(b.input.clone(), b.rows.clone()),
    }
}

/// `steps` training steps of `cfg` on batches of `records` (batched by
/// length as `train` does), each run both ways after one untimed warm-up
/// step; `device` is the plain device the base model lives on.
pub fn train_steps(
    base: CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    cfg: &SftConfig,
    steps: usize,
    device: &Device,
) -> Result<[StepTiming; 2]> {
    let how = cfg.answer_loss();
    let items: Vec<Encoded> = records
        .iter()
        .take((steps + 1) * cfg.batch_size)
        .map(|r| encode_with(tk, r, &how))
        .collect::<Result<_>>()?;
    if items.len() < (steps + 1) * cfg.batch_size {
        return Err(Error::Invalid(format!(
            "{} records make fewer than {} batches of {}",
            items.len(),
            steps + 1,
            cfg.batch_size
        )));
    }
    let ad = device.clone().autodiff();
    let mut model = with_adapters(base.fork(&ad).train(), tk, cfg, &ad)?;
    let mut optim = AdamWConfig::new().init();
    let lengths: Vec<usize> = items.iter().map(|e| e.input.len()).collect();
    let order: Vec<usize> = (0..items.len()).collect();
    let pad = tk.id(PAD);
    let mut out = [Head::Everywhere, Head::Scored].map(|head| StepTiming {
        head,
        steps: 0,
        tokens: 0,
        seconds: 0.0,
    });
    for (i, chunk) in batches(&order, &lengths, cfg.batch_size, cfg.seed).iter().enumerate() {
        let group: Vec<Encoded> = chunk.iter().map(|&k| items[k].clone()).collect();
        let bt = batch(&group, pad, &ad);
        for t in out.iter_mut() {
            let t0 = Instant::now();
            let (loss, _, _) = sft_loss(logits(&model, &bt, t.head), &bt, cfg.lambda);
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(cfg.optim.lr, model, grads);
            if i > 0 {
                t.steps += 1;
                t.tokens += chunk.iter().map(|&k| lengths[k]).sum::<usize>();
                t.seconds += t0.elapsed().as_secs_f64();
            }
        }
    }
    Ok(out)
}

/// `train_steps` on the base model `base_dir` and the training records of
/// the SFT data directory `data`, with the preset's configuration.
pub fn from_dirs(
    base_dir: &Path,
    data: &Path,
    preset: bevpilot_core::Preset,
    steps: usize,
) -> Result<(SftConfig, [StepTiming; 2])> {
    let records = crate::stage::read_records(data, crate::sftdata::TRAIN)?;
    let spec = crate::control::ControlSpec::load(data)?;
    let device = Device::flex();
    let (_, base, tk) = crate::stage::train::load_model_with(base_dir, &spec, &device)?;
    let cfg = SftConfig::preset(preset, 0);
    let timings = train_steps(base, &tk, &records, &cfg, steps, &device)?;
    Ok((cfg, timings))
}
