//! `bevpilot quantize-gptq`: the stage over a run directory. Reads the
//! merged SFT model (RUN/sft/merged) and the SFT data, calibrates GPTQ on
//! `samples` training records (the study's 128), writes RUN/gptq (the GPTQ
//! checkpoint), reads it back to check the dequantized weights bit for bit,
//! then compares FP32, GPTQ and RTN on the validation split (`metrics.json`).
//! Finished layers are kept in RUN/gptq/partial, so a killed run resumes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bevpilot_core::progress::ProgressBar;
use bevpilot_core::seeds::derive;
use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::{Preset, RunDir};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sft_lora::llm::CausalLm;
use sft_lora::sftdata::{SftRecord, TRAIN, VAL};
use sft_lora::stage::read_records;
use sft_lora::tokenizer::TextTokenizer;

use crate::checkpoint::{self, quantize_config};
use crate::error::{Error, Result};
use crate::eval::{agreement, answers, text_perplexity, weight_bytes, Agreement, TextPerplexity, WeightBytes};
use crate::gptq::GptqConfig;
use crate::model::{quantize_model, Method};

pub const METRICS: &str = "metrics.json";
pub const PARTIAL: &str = "partial";

/// What a user may set; kept in the stage's record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    /// Calibration draw seed (default 0).
    pub seed: Option<u64>,
    /// FP32 model directory (default RUN/sft/merged).
    pub model: Option<PathBuf>,
    /// SFT data (default RUN/sft/data).
    pub data: Option<PathBuf>,
    /// Output directory (default RUN/gptq).
    pub out: Option<PathBuf>,
    /// Overrides of the preset's GPTQ configuration (JSON, GPTQ's names).
    pub config: serde_json::Value,
    /// Calibration records (default: the preset's).
    pub samples: Option<usize>,
    /// Validation records the three models are compared on, evenly spaced
    /// over the split (default: the preset's; 0 = all).
    pub validation: Option<usize>,
}

/// The quantization stage of a run directory.
pub struct GptqStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: Options,
}

impl GptqStage {
    pub fn new(run: RunDir, preset: Preset, opts: Options) -> Self {
        Self { run, preset, opts }
    }

    /// The stage as `pipeline` runs it: with the options recorded in RUN/gptq.
    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.gptq()))
    }

    pub fn gptq_config(&self) -> Result<GptqConfig> {
        Ok(bevpilot_core::config::merged(
            &default_gptq(self.preset),
            self.opts.config.clone(),
            "the quantize-gptq options",
        )?)
    }

    fn samples(&self) -> usize {
        self.opts.samples.unwrap_or_else(|| default_samples(self.preset))
    }

    fn validation(&self) -> usize {
        self.opts.validation.unwrap_or_else(|| default_validation(self.preset))
    }

    fn model_dir(&self) -> PathBuf {
        self.opts.model.clone().unwrap_or_else(|| self.run.sft_merged())
    }

    fn data(&self) -> PathBuf {
        self.opts.data.clone().unwrap_or_else(|| self.run.sft_data())
    }
}

impl Stage for GptqStage {
    fn name(&self) -> &'static str {
        "quantize-gptq"
    }

    fn dir(&self) -> PathBuf {
        self.opts.out.clone().unwrap_or_else(|| self.run.gptq())
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        let mut v = sft_lora::stage::model_inputs(&self.model_dir(), "FP32 model", "sft-lora train");
        v.extend(sft_lora::stage::record_inputs(&self.data()));
        Ok(v)
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::json!({
            "gptq": self.gptq_config()?,
            "samples": self.samples(),
            "validation": self.validation(),
            "seed": self.opts.seed.unwrap_or(0),
        }))
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        [
            checkpoint::WEIGHTS,
            "config.json",
            checkpoint::QUANTIZE_CONFIG,
            "tokenizer.json",
            sft_lora::control::CONTROL,
            METRICS,
        ]
        .map(String::from)
        .to_vec()
    }

    fn verify(&self) -> Result<(), BoxError> {
        read_metrics(&self.dir())?;
        Ok(())
    }

    fn scratch(&self) -> Vec<PathBuf> {
        vec![self.dir().join(PARTIAL)]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        run_stage(self, progress)?;
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        Ok(table(&read_metrics(&self.dir())?).trim_end().to_string())
    }
}

/// The calibration set's size per preset: the study's 128 on quick and paper.
pub fn default_samples(preset: Preset) -> usize {
    match preset {
        Preset::Tiny => 16,
        Preset::Quick | Preset::Paper => 128,
    }
}

/// Validation records the stage compares the models on: quick's split
/// (3600) takes three greedy decodes and two perplexity passes per record,
/// ten minutes here; 900 evenly spaced records cover every scenario and
/// give the agreement to about +-0.5 %.
pub fn default_validation(preset: Preset) -> usize {
    match preset {
        Preset::Tiny | Preset::Paper => 0,
        Preset::Quick => 900,
    }
}

/// GPTQ's group size per preset (the tiny model is only 32 wide).
pub fn default_gptq(preset: Preset) -> GptqConfig {
    GptqConfig {
        group_size: if preset == Preset::Tiny { 32 } else { 128 },
        ..GptqConfig::default()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Perplexity {
    pub fp32: f64,
    pub gptq: f64,
    pub rtn: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Agreements {
    pub gptq: Agreement,
    pub rtn: Agreement,
}

/// `metrics.json` of the stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GptqMetrics {
    pub config: GptqConfig,
    pub checkpoint_format: String,
    pub calibration_samples: usize,
    pub calibration_tokens: usize,
    pub validation_records: usize,
    /// Perplexity of the validation answers (prompt masked, as in SFT).
    pub perplexity: Perplexity,
    /// (GPTQ / FP32 - 1) and (RTN / FP32 - 1) in percent.
    pub perplexity_increase_pct: Perplexity,
    /// Perplexity of the whole validation text, prompt included.
    pub perplexity_full_text: Perplexity,
    /// Agreement of greedy constrained decoding with the FP32 model.
    pub agreement: Agreements,
    /// Bytes of the quantized linears' weights.
    pub weight_bytes: WeightBytes,
    pub int4_weight_fraction: f64,
    pub bits_per_weight: f64,
    pub file_bytes: WeightBytes,
    pub quantize_seconds: f64,
    pub layer_seconds: Vec<f64>,
    pub max_damp: f64,
}

fn bar(show: bool, what: &str, unit: &str) -> ProgressBar {
    bevpilot_core::progress::bar(show, 0, what, unit)
}

/// `samples` training records drawn without replacement from the seed, as token ids.
pub fn calibration(tk: &TextTokenizer, train: &[SftRecord], samples: usize, seed: u64) -> Result<Vec<Vec<u32>>> {
    let mut idx: Vec<usize> = (0..train.len()).collect();
    idx.sort_by_key(|&i| derive(seed, &[0xca1, i as u64]));
    idx.truncate(samples);
    idx.sort_unstable();
    idx.iter()
        .map(|&i| {
            let e = sft_lora::chat::encode(tk, &train[i])?;
            let mut ids = e.input;
            ids.push(*e.target.last().expect("a non-empty record"));
            Ok(ids)
        })
        .collect()
}

pub fn read_metrics(dir: &Path) -> Result<GptqMetrics> {
    Ok(bevpilot_core::config::load(&dir.join(METRICS))?)
}

/// Quantizes layer by layer (resuming from RUN/gptq/partial), writes the
/// checkpoint, reads it back and compares FP32, GPTQ and RTN.
fn run_stage(stage: &GptqStage, progress: bool) -> Result<GptqMetrics> {
    let out = stage.dir();
    let gcfg = stage.gptq_config()?;
    let samples = stage.samples();
    let model_dir = stage.model_dir();
    let data = stage.data();
    let device = Device::flex();
    let (llm_cfg, fp32, tk) = sft_lora::stage::load_model(&model_dir, &device)?;
    let train = read_records(&data, TRAIN)?;
    let val = sft_lora::sftdata::evenly_spaced(&read_records(&data, VAL)?, stage.validation());
    let calib = calibration(&tk, &train, samples, stage.opts.seed.unwrap_or(0))?;
    let partial = out.join(PARTIAL);
    // GPTQ, layer by layer.
    let t0 = Instant::now();
    let b = bar(progress, "quantize-gptq", "layers");
    let q = quantize_model(
        fp32.clone(),
        &calib,
        &gcfg,
        Method::Gptq,
        Some(&partial),
        &mut |i, n| {
            b.set_length(n as u64);
            b.set_position(i as u64);
        },
    )?;
    b.finish_and_clear();
    let quantize_seconds = t0.elapsed().as_secs_f64();
    let qc = quantize_config(&gcfg, q.v1, false);
    checkpoint::save(&out, &llm_cfg, &q.model, &q.linears, &qc, &model_dir)?;
    // What a loader gets back must be what was computed.
    let loaded = checkpoint::load(&out, &device)?;
    let export = bevpilot_core::train::weights::export_tensors::<CausalLm>;
    if export(&loaded.model) != export(&q.model) {
        return Err(Error::Invalid(format!(
            "{}: the checkpoint does not load back to the quantized weights",
            out.display()
        )));
    }
    let rtn = quantize_model(fp32.clone(), &[], &gcfg, Method::Rtn, None, &mut |_, _| {})?;
    let (ppl, full, agreement) = compare(&fp32, &loaded.model, &rtn.model, &tk, &val, &device, progress)?;
    let (wb, bits) = weight_bytes(&q.linears);
    let file_bytes = WeightBytes {
        fp32: file_len(&model_dir.join(checkpoint::WEIGHTS)),
        int4: file_len(&out.join(checkpoint::WEIGHTS)),
    };
    let m = GptqMetrics {
        config: gcfg,
        checkpoint_format: qc.checkpoint_format.clone(),
        calibration_samples: calib.len(),
        calibration_tokens: calib.iter().map(Vec::len).sum(),
        validation_records: val.len(),
        perplexity_increase_pct: Perplexity {
            fp32: 0.0,
            gptq: 100.0 * (ppl.gptq / ppl.fp32 - 1.0),
            rtn: 100.0 * (ppl.rtn / ppl.fp32 - 1.0),
        },
        perplexity: ppl,
        perplexity_full_text: full,
        agreement,
        int4_weight_fraction: wb.int4 as f64 / wb.fp32 as f64,
        weight_bytes: wb,
        bits_per_weight: bits,
        file_bytes,
        quantize_seconds,
        layer_seconds: q.layer_seconds,
        max_damp: q.max_damp,
    };
    bevpilot_core::io::write_json(&out.join(METRICS), &m)?;
    let _ = std::fs::remove_dir_all(&partial);
    Ok(m)
}

fn file_len(p: &Path) -> usize {
    std::fs::metadata(p).map(|m| m.len() as usize).unwrap_or(0)
}

/// Perplexities (of the answers, then of the full text) and decoding
/// agreement of the three models.
pub fn compare(
    fp32: &CausalLm,
    gptq: &CausalLm,
    rtn: &CausalLm,
    tk: &TextTokenizer,
    val: &[SftRecord],
    device: &Device,
    progress: bool,
) -> Result<(Perplexity, Perplexity, Agreements)> {
    let (ppl, full) = perplexities(fp32, gptq, rtn, tk, val, device)?;
    let b = bar(progress, "quantize-gptq eval", "decodes");
    b.set_length(3 * val.len() as u64);
    let tick = || b.inc(1);
    let reference = answers(fp32, tk, val, device, &tick)?;
    let g = answers(gptq, tk, val, device, &tick)?;
    let r = answers(rtn, tk, val, device, &tick)?;
    b.finish_and_clear();
    let agreements = Agreements {
        gptq: agreement(&reference, &g),
        rtn: agreement(&reference, &r),
    };
    Ok((ppl, full, agreements))
}

/// The answers' and the full text's perplexities of the three models.
fn perplexities(
    fp32: &CausalLm,
    gptq: &CausalLm,
    rtn: &CausalLm,
    tk: &TextTokenizer,
    val: &[SftRecord],
    device: &Device,
) -> Result<(Perplexity, Perplexity)> {
    let [f, g, r] = [fp32, gptq, rtn].map(|m| text_perplexity(m, tk, val, device));
    let [f, g, r] = [f?, g?, r?];
    let pick = |k: fn(&TextPerplexity) -> f64| Perplexity {
        fp32: k(&f),
        gptq: k(&g),
        rtn: k(&r),
    };
    Ok((pick(|p| p.answer), pick(|p| p.full_text)))
}

/// `quantize-gptq eval --model GPTQ_DIR --fp32 DIR --data DIR`: the
/// comparison for an existing checkpoint (RTN recomputed from the FP32 model).
pub fn eval_command(gptq_dir: &Path, fp32_dir: &Path, data: &Path, progress: bool) -> Result<(Perplexity, Agreements)> {
    let device = Device::flex();
    let (_, fp32, tk) = sft_lora::stage::load_model(fp32_dir, &device)?;
    let loaded = checkpoint::load(gptq_dir, &device)?;
    let cfg = GptqConfig {
        bits: loaded.quantize.bits,
        group_size: loaded.quantize.group_size,
        sym: loaded.quantize.sym,
        ..GptqConfig::default()
    };
    let rtn = quantize_model(fp32.clone(), &[], &cfg, Method::Rtn, None, &mut |_, _| {})?;
    let val = read_records(data, VAL)?;
    let (ppl, _, agreements) = compare(&fp32, &loaded.model, &rtn.model, &tk, &val, &device, progress)?;
    Ok((ppl, agreements))
}

/// The report as a table.
pub fn table(m: &GptqMetrics) -> String {
    let mut s = String::new();
    let f = &m.perplexity_full_text;
    s.push_str(&format!(
        "{:<10} {:>18} {:>10} {:>20} {:>16} {:>20}\n",
        "model", "answer perplexity", "vs FP32", "full-text perplexity", "maneuver agree", "control-token agree"
    ));
    s.push_str(&format!(
        "{:<10} {:>18.4} {:>10} {:>20.2} {:>16} {:>20}\n",
        "FP32", m.perplexity.fp32, "-", f.fp32, "-", "-"
    ));
    let rows = [
        (
            "GPTQ",
            m.perplexity.gptq,
            m.perplexity_increase_pct.gptq,
            f.gptq,
            m.agreement.gptq,
        ),
        (
            "RTN",
            m.perplexity.rtn,
            m.perplexity_increase_pct.rtn,
            f.rtn,
            m.agreement.rtn,
        ),
    ];
    for (name, p, inc, full, a) in rows {
        s.push_str(&format!(
            "{:<10} {:>18.4} {:>9.2}% {:>20.2} {:>15.1}% {:>19.1}%\n",
            format!("{name} {}b", m.config.bits),
            p,
            inc,
            full,
            100.0 * a.maneuver,
            100.0 * a.control_tokens
        ));
    }
    s.push_str(&format!(
        "weights of the quantized linears: FP32 {} B, Int{} {} B ({:.1} %, {:.2} bits/weight); files {} B -> {} B\n",
        m.weight_bytes.fp32,
        m.config.bits,
        m.weight_bytes.int4,
        100.0 * m.int4_weight_fraction,
        m.bits_per_weight,
        m.file_bytes.fp32,
        m.file_bytes.int4
    ));
    let per_layer: Vec<String> = m.layer_seconds.iter().map(|t| format!("{t:.2}")).collect();
    s.push_str(&format!(
        "quantization: {:.1} s ({} calibration sequences, {} tokens; per layer {} s), format {}\n",
        m.quantize_seconds,
        m.calibration_samples,
        m.calibration_tokens,
        per_layer.join(" / "),
        m.checkpoint_format
    ));
    s
}
