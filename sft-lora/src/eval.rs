//! `sft-lora eval`: greedy constrained decoding on the validation split,
//! scored against the expert. Maneuver accuracy (and its macro average over
//! the expert's maneuvers), control-token accuracy (maneuver, speed and
//! steering tokens exactly right), target-speed and steering MAE of the
//! decoded bin centres against the expert's continuous values, reason
//! accuracy, perplexity of the answer tokens, and the latency of one
//! decision (prefill of the prompt + the answer token by token with the KV
//! cache); overall, per scenario and per maneuver, each beside a trivial
//! baseline: the maneuver the instruction implies, the target speed v + a
//! tau (the ego's measured acceleration held, which the prompt does not
//! carry since v4), steering 0. A second speed baseline holds the current
//! speed (dv = 0, from the prompt alone): a model whose speed error matches
//! it has not learned the speed from the scene.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use bevpilot_core::config::variant_name;
use bevpilot_core::stats::quantile;
use burn::tensor::{Device, Int, Tensor, TensorData};
use dataset_gen::sim::expert::{Maneuver, Reason};
use dataset_gen::sim::scenario::{EgoConfig, Task};
use dataset_gen::sim::ScenarioKind;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::chat::{encode, prompt_ids};
use crate::error::Result;
use crate::grammar::Grammar;
use crate::llm::{CausalLm, KvCache};
use crate::sftdata::SftRecord;
use crate::tokenizer::{TextTokenizer, PAD};
use crate::train::validation_stats;

/// Last-position logits [V] of `tokens` continuing `cache`.
fn next_logits(model: &CausalLm, tokens: &[u32], cache: &mut KvCache, device: &Device) -> Vec<f32> {
    let ids: Vec<i64> = tokens.iter().map(|&t| t as i64).collect();
    let input = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, tokens.len()]), device);
    let logits = model.forward(input, Some(cache)); // [1, t, V]
    let [_, t, v] = logits.dims();
    logits
        .narrow(1, t - 1, 1)
        .reshape([v])
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 logits")
}

/// Greedy decoding of the answer to `prompt` under the grammar: every token
/// is the most likely one the grammar allows. Returns the answer's tokens
/// (without the end token's successors) and the seconds it took.
pub fn decide(model: &CausalLm, grammar: &Grammar, prompt: &[u32], device: &Device) -> (Vec<u32>, f64) {
    decide_excluding(model, grammar, &[], prompt, device)
}

/// One record's decode: the answer's tokens, the seconds it took and the
/// prompt's length in tokens.
pub type Decided = (Vec<u32>, f64, usize);

/// [`decide`] on every record, in record order; `on(done, total)` reports
/// progress. Records decode on the rayon pool, a few at a time (one
/// decode's one-token matrices cannot keep the cores busy); each decode's
/// seconds are its own, measured on the thread that ran it.
pub fn decide_all(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
    on: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<Decided>> {
    let grammar = Grammar::new(tk)?;
    let done = AtomicUsize::new(0);
    records
        .par_iter()
        .map(|rec| {
            let prompt = prompt_ids(tk, &rec.messages[0].content, &rec.messages[1].content)?;
            let (answer, secs) = decide(model, &grammar, &prompt, device);
            on(done.fetch_add(1, Ordering::Relaxed) + 1, records.len());
            Ok((answer, secs, prompt.len()))
        })
        .collect()
}

/// `decide` with the `excluded` maneuvers ruled out.
pub fn decide_excluding(
    model: &CausalLm,
    grammar: &Grammar,
    excluded: &[Maneuver],
    prompt: &[u32],
    device: &Device,
) -> (Vec<u32>, f64) {
    let start = grammar.start(excluded);
    let t0 = Instant::now();
    let mut cache = KvCache::new();
    let logits = next_logits(model, prompt, &mut cache, device);
    let answer = grammar.decode_from(start, logits, |token| next_logits(model, &[token], &mut cache, device));
    (answer, t0.elapsed().as_secs_f64())
}

/// Tallies of one group of decisions, for the model and the baseline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Group {
    pub records: usize,
    pub maneuver_accuracy: f64,
    pub speed_mae_mps: f64,
    pub steer_mae: f64,
    pub baseline_maneuver_accuracy: f64,
    pub baseline_speed_mae_mps: f64,
    pub baseline_steer_mae: f64,
    /// Target-speed MAE of holding the current speed [m/s] (0 in files
    /// written before it was reported).
    #[serde(default)]
    pub hold_speed_mae_mps: f64,
    /// How much of the expert's control the answers carry: the
    /// least-squares slope through 0 of the answer's speed change (target
    /// less the current speed) on the expert's, sum(a e) / sum(e^2); 1 for
    /// the expert's own changes, 0 for holding the speed always, under 1
    /// when the answers shrink towards holding it. 0 in files written
    /// before it was reported.
    #[serde(default)]
    pub speed_gain: f64,
    /// The same slope for the steering residual: the steering less the
    /// reference of the expert's maneuver (`ControlSpec::steer_reference`),
    /// so 0 keeps the lane and 1 steers as the expert does.
    #[serde(default)]
    pub steer_gain: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct Tally {
    n: usize,
    man: [usize; 2],
    speed: [f64; 2],
    steer: [f64; 2],
    hold: f64,
    /// sum(a e) and sum(e^2) of the speed change and the steering residual.
    gain: [[f64; 2]; 2],
}

impl Tally {
    /// One decision: (maneuver right, |speed error|, |steering error|) of
    /// the model and the baseline, the speed error of holding the speed,
    /// and the (answer, expert) changes the gains are fitted on.
    fn add(&mut self, model: (bool, f64, f64), base: (bool, f64, f64), hold: f64, changes: Changes) {
        self.n += 1;
        self.hold += hold;
        for (g, (a, e)) in self.gain.iter_mut().zip(changes) {
            g[0] += a * e;
            g[1] += e * e;
        }
        for (i, (m, v, s)) in [model, base].into_iter().enumerate() {
            self.man[i] += usize::from(m);
            self.speed[i] += v;
            self.steer[i] += s;
        }
    }

    fn group(&self) -> Group {
        let n = self.n.max(1) as f64;
        Group {
            records: self.n,
            maneuver_accuracy: self.man[0] as f64 / n,
            speed_mae_mps: self.speed[0] / n,
            steer_mae: self.steer[0] / n,
            baseline_maneuver_accuracy: self.man[1] as f64 / n,
            baseline_speed_mae_mps: self.speed[1] / n,
            baseline_steer_mae: self.steer[1] / n,
            hold_speed_mae_mps: self.hold / n,
            speed_gain: gain(self.gain[0]),
            steer_gain: gain(self.gain[1]),
        }
    }
}

/// The (answer, expert) speed change [m/s] and steering residual of one decision.
type Changes = [(f64, f64); 2];

/// sum(a e) / sum(e^2), 0 where the expert never changed anything.
pub(crate) fn gain([ae, ee]: [f64; 2]) -> f64 {
    if ee > 0.0 {
        ae / ee
    } else {
        0.0
    }
}

/// What `sft-lora eval` reports (`metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftMetrics {
    pub records: usize,
    pub maneuver_accuracy: f64,
    /// Maneuver accuracy averaged over the expert's maneuvers (each counts once).
    pub macro_maneuver_accuracy: f64,
    /// Share of the three control tokens (maneuver, speed, steering) decoded exactly.
    pub control_token_accuracy: f64,
    /// [m/s]
    pub speed_mae_mps: f64,
    pub steer_mae: f64,
    pub reason_accuracy: f64,
    /// exp of the mean NLL of the answer tokens (teacher forcing).
    pub perplexity: f64,
    /// Answers that failed to parse (0: the grammar holds).
    pub unparsed: usize,
    pub mean_prompt_tokens: f64,
    pub mean_answer_tokens: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// All records as one group: the model's figures and the trivial
    /// baseline's (`baseline_*`) side by side (`baseline` in files written
    /// before the name said what it holds).
    #[serde(alias = "baseline")]
    pub overall: Group,
    pub baseline_macro_maneuver_accuracy: f64,
    /// By expert maneuver and by scenario.
    pub by_maneuver: BTreeMap<String, Group>,
    pub by_scenario: BTreeMap<String, Group>,
    /// Decisions by the expert's maneuver, then by the answer's
    /// (`unparsed` for an answer that does not parse): where the macro
    /// accuracy goes. Empty in files written before it was reported.
    #[serde(default)]
    pub confusion: BTreeMap<String, BTreeMap<String, usize>>,
    /// Macro maneuver accuracy with the timing of a maneuver's start and
    /// end forgiven by `TIMING_TOLERANCE_STEPS` decisions ([`timing_tolerant`]),
    /// the model's and the instruction's default; 0 in files written
    /// before it was reported.
    #[serde(default)]
    pub timing_tolerant_macro_maneuver_accuracy: f64,
    #[serde(default)]
    pub baseline_timing_tolerant_macro_maneuver_accuracy: f64,
    /// The same by the expert's maneuver.
    #[serde(default)]
    pub timing_tolerant_by_maneuver: BTreeMap<String, f64>,
    #[serde(default)]
    pub baseline_timing_tolerant_by_maneuver: BTreeMap<String, f64>,
}

/// How many decisions early or late a maneuver's start or end may come
/// for [`timing_tolerant`] (0.3 s at 10 Hz).
pub const TIMING_TOLERANCE_STEPS: u32 = 3;

/// One decision for [`timing_tolerant`]: episode, step, the expert's
/// maneuver and the answered one (None: unparsed).
pub type Timed = (u64, u32, Maneuver, Option<Maneuver>);

/// Per expert maneuver, the share of its logged decisions whose answer is
/// the maneuver the expert chose at that step or at a logged step of the
/// same episode at most `k` steps away: a brake or a lane change started or
/// ended up to `k` decisions early or late counts as right, a maneuver the
/// expert did not choose nearby does not. The expert's maneuvers are
/// thresholds on continuous quantities (`brake` is its deceleration
/// passing `BRAKE_DECEL`), so the strict accuracy counts every such
/// boundary missed by a step as wrong. `k` 0 is the strict accuracy.
pub fn timing_tolerant(decisions: &[Timed], k: u32) -> BTreeMap<String, f64> {
    let at: BTreeMap<(u64, u32), Maneuver> = decisions.iter().map(|&(e, s, m, _)| ((e, s), m)).collect();
    let mut tally: BTreeMap<String, [usize; 2]> = BTreeMap::new();
    for &(e, s, expert, answered) in decisions {
        let right = answered.is_some_and(|a| (s.saturating_sub(k)..=s + k).any(|t| at.get(&(e, t)) == Some(&a)));
        let t = tally.entry(variant_name(&expert)).or_default();
        t[0] += usize::from(right);
        t[1] += 1;
    }
    tally
        .into_iter()
        .map(|(m, [right, n])| (m, right as f64 / n as f64))
        .collect()
}

fn macro_mean(by: &BTreeMap<String, f64>) -> f64 {
    by.values().sum::<f64>() / by.len().max(1) as f64
}

/// One validation decision as `sft-lora eval` answered it (a line of
/// `answers.jsonl` beside `metrics.json`): where a metric's misses lie, by
/// episode and step, with the prompt that gave them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Answered {
    pub episode: u64,
    pub step: u32,
    pub scenario: ScenarioKind,
    pub counterfactual: bool,
    pub prompt: String,
    /// The decoded answer text.
    pub answer: String,
    pub expert: Maneuver,
    /// None where the answer does not parse.
    pub answered: Option<Maneuver>,
    /// Target speeds [m/s]: the expert's, the answer's and the copy baseline's (v + a tau).
    pub expert_speed: f64,
    pub answered_speed: Option<f64>,
    pub baseline_speed: f64,
    pub expert_steer: f64,
    pub answered_steer: Option<f64>,
    pub expert_reason: Reason,
    pub answered_reason: Option<Reason>,
}

/// The maneuver the instruction alone implies (the baseline's guess).
pub fn instructed_maneuver(task: Task, lane: usize) -> Maneuver {
    match task {
        Task::KeepLane => Maneuver::KeepLane,
        Task::Follow | Task::Overtake { .. } => Maneuver::Follow,
        Task::ChangeLane { to } if to > lane => Maneuver::ChangeLeft,
        Task::ChangeLane { to } if to < lane => Maneuver::ChangeRight,
        Task::ChangeLane { .. } => Maneuver::KeepLane,
    }
}

/// Decodes every record ([`decide_all`]) and scores it; `on_record(done,
/// total)` reports progress. Returns the metrics and each record's answer.
pub fn evaluate(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
    on_record: &(dyn Fn(usize, usize) + Sync),
) -> Result<(SftMetrics, Vec<Answered>)> {
    let spec = tk.spec;
    let tau = EgoConfig::default().speed_tau_s;
    let (mut tok, mut reason, mut unparsed) = (0usize, 0usize, 0usize);
    let (mut prompt_tokens, mut answer_tokens) = (0usize, 0usize);
    let mut latencies = Vec::with_capacity(records.len());
    let mut all = Tally::default();
    let mut by_maneuver: BTreeMap<String, Tally> = BTreeMap::new();
    let mut by_scenario: BTreeMap<String, Tally> = BTreeMap::new();
    let mut confusion: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
    let decided = decide_all(model, tk, records, device, on_record)?;
    let mut answers = Vec::with_capacity(records.len());
    for (rec, (answer, secs, prompt_len)) in records.iter().zip(decided) {
        latencies.push(secs * 1e3);
        prompt_tokens += prompt_len;
        answer_tokens += answer.len();
        let (c, ego) = (&rec.control, &rec.scene.ego);
        let reference = spec.steer_reference(c.maneuver, &rec.scene.road, ego);
        let expert = (c.target_speed - ego.speed, c.steer - reference);
        let text = tk.decode(&answer)?;
        // The parsed answer with the target speed and steering it decodes to.
        let decoded = spec.parse(&text).ok().map(|a| {
            let speed = spec.target_speed(a.speed_bin, ego);
            let steer = spec.steer_value(a.steer_bin, a.maneuver, &rec.scene.road, ego);
            (a, speed, steer)
        });
        let answered_maneuver = decoded
            .as_ref()
            .map_or("unparsed".to_string(), |d| variant_name(&d.0.maneuver));
        *confusion
            .entry(variant_name(&c.maneuver))
            .or_default()
            .entry(answered_maneuver)
            .or_default() += 1;
        let baseline_speed = (ego.speed + ego.accel * tau).max(0.0);
        answers.push(Answered {
            episode: rec.episode,
            step: rec.step,
            scenario: rec.scenario,
            counterfactual: rec.counterfactual,
            prompt: rec.messages[1].content.clone(),
            answer: text,
            expert: c.maneuver,
            answered: decoded.as_ref().map(|d| d.0.maneuver),
            expert_speed: c.target_speed,
            answered_speed: decoded.as_ref().map(|d| d.1),
            baseline_speed,
            expert_steer: c.steer,
            answered_steer: decoded.as_ref().map(|d| d.2),
            expert_reason: c.reason,
            answered_reason: decoded.as_ref().map(|d| d.0.reason),
        });
        // An answer that does not parse changes nothing.
        let mut answered = (0.0, 0.0);
        let model_scores = match decoded {
            Some((a, speed, steer)) => {
                answered = (speed - ego.speed, steer - reference);
                tok += usize::from(a.maneuver == c.maneuver)
                    + usize::from(a.speed_bin == spec.speed_bin(c.target_speed, ego))
                    + usize::from(a.steer_bin == spec.steer_bin(c.steer, c.maneuver, &rec.scene.road, ego));
                reason += usize::from(a.reason == c.reason);
                (
                    a.maneuver == c.maneuver,
                    (speed - c.target_speed).abs(),
                    (steer - c.steer).abs(),
                )
            }
            None => {
                unparsed += 1;
                (false, c.target_speed.abs(), c.steer.abs())
            }
        };
        let base = (
            instructed_maneuver(rec.scene.task, ego.lane) == c.maneuver,
            (baseline_speed - c.target_speed).abs(),
            c.steer.abs(),
        );
        for t in [
            &mut all,
            by_maneuver.entry(variant_name(&c.maneuver)).or_default(),
            by_scenario.entry(variant_name(&rec.scenario)).or_default(),
        ] {
            t.add(
                model_scores,
                base,
                (ego.speed - c.target_speed).abs(),
                [(answered.0, expert.0), (answered.1, expert.1)],
            );
        }
    }
    let encoded: Vec<_> = records.iter().map(|r| encode(tk, r)).collect::<Result<_>>()?;
    let ctrl = validation_stats(model, &encoded, tk.id(PAD), 0.0, None, 0, device).ctrl;
    let n = records.len().max(1) as f64;
    let groups = |m: &BTreeMap<String, Tally>| -> BTreeMap<String, Group> {
        m.iter().map(|(k, t)| (k.clone(), t.group())).collect()
    };
    let by_maneuver = groups(&by_maneuver);
    let macro_of = |f: fn(&Group) -> f64| by_maneuver.values().map(f).sum::<f64>() / by_maneuver.len().max(1) as f64;
    let overall = all.group();
    // Counterfactual records have no neighbouring steps: left out.
    let logged = || records.iter().zip(&answers).filter(|(r, _)| !r.counterfactual);
    let timed: Vec<Timed> = logged()
        .map(|(r, a)| (r.episode, r.step, a.expert, a.answered))
        .collect();
    let instructed: Vec<Timed> = logged()
        .map(|(r, a)| {
            let m = instructed_maneuver(r.scene.task, r.scene.ego.lane);
            (r.episode, r.step, a.expert, Some(m))
        })
        .collect();
    let tolerant = timing_tolerant(&timed, TIMING_TOLERANCE_STEPS);
    let tolerant_baseline = timing_tolerant(&instructed, TIMING_TOLERANCE_STEPS);
    let metrics = SftMetrics {
        records: records.len(),
        maneuver_accuracy: overall.maneuver_accuracy,
        macro_maneuver_accuracy: macro_of(|g| g.maneuver_accuracy),
        control_token_accuracy: tok as f64 / (3.0 * n),
        speed_mae_mps: overall.speed_mae_mps,
        steer_mae: overall.steer_mae,
        reason_accuracy: reason as f64 / n,
        perplexity: ctrl.exp(),
        unparsed,
        mean_prompt_tokens: prompt_tokens as f64 / n,
        mean_answer_tokens: answer_tokens as f64 / n,
        latency_p50_ms: quantile(&latencies, 0.5),
        latency_p99_ms: quantile(&latencies, 0.99),
        overall,
        baseline_macro_maneuver_accuracy: macro_of(|g| g.baseline_maneuver_accuracy),
        by_maneuver,
        by_scenario: groups(&by_scenario),
        confusion,
        timing_tolerant_macro_maneuver_accuracy: macro_mean(&tolerant),
        baseline_timing_tolerant_macro_maneuver_accuracy: macro_mean(&tolerant_baseline),
        timing_tolerant_by_maneuver: tolerant,
        baseline_timing_tolerant_by_maneuver: tolerant_baseline,
    };
    Ok((metrics, answers))
}

/// The metrics as tables: the headline numbers, then per scenario and per
/// maneuver, each beside the trivial baseline.
pub fn table(m: &SftMetrics) -> String {
    let mut s = String::new();
    let mut row = |k: &str, v: String| s.push_str(&format!("{k:<30} {v}\n"));
    let pct = |x: f64| format!("{:.1} %", 100.0 * x);
    row("records", m.records.to_string());
    row(
        "maneuver accuracy",
        format!(
            "{} (baseline {})",
            pct(m.maneuver_accuracy),
            pct(m.overall.baseline_maneuver_accuracy)
        ),
    );
    row(
        "macro maneuver accuracy",
        format!(
            "{} (baseline {})",
            pct(m.macro_maneuver_accuracy),
            pct(m.baseline_macro_maneuver_accuracy)
        ),
    );
    row(
        "macro, +-0.3 s of timing",
        format!(
            "{} (baseline {})",
            pct(m.timing_tolerant_macro_maneuver_accuracy),
            pct(m.baseline_timing_tolerant_macro_maneuver_accuracy)
        ),
    );
    let by: Vec<String> = m
        .timing_tolerant_by_maneuver
        .iter()
        .map(|(k, v)| {
            let base = m.baseline_timing_tolerant_by_maneuver.get(k).copied().unwrap_or(0.0);
            format!("{k} {} ({})", pct(*v), pct(base))
        })
        .collect();
    if !by.is_empty() {
        row("  by maneuver", by.join(", "));
    }
    row("control-token accuracy", pct(m.control_token_accuracy));
    row(
        "target-speed MAE",
        format!(
            "{:.3} m/s (baseline {:.3}, holding the speed {:.3})",
            m.speed_mae_mps, m.overall.baseline_speed_mae_mps, m.overall.hold_speed_mae_mps
        ),
    );
    row(
        "steering MAE",
        format!("{:.4} (baseline {:.4})", m.steer_mae, m.overall.baseline_steer_mae),
    );
    row(
        "gain on the expert's change",
        format!(
            "speed {:.2}, steering {:.2} (1: as large as the expert's, 0: none)",
            m.overall.speed_gain, m.overall.steer_gain
        ),
    );
    row("reason accuracy", pct(m.reason_accuracy));
    row("answer perplexity", format!("{:.3}", m.perplexity));
    row("unparsed answers", m.unparsed.to_string());
    row("mean prompt tokens", format!("{:.1}", m.mean_prompt_tokens));
    row(
        "decision latency p50 / p99",
        format!("{:.2} / {:.2} ms", m.latency_p50_ms, m.latency_p99_ms),
    );
    s.push_str(&format!(
        "{:<24} {:>7} {:>17} {:>28} {:>21} {:>12}\n",
        "group", "records", "maneuver (base)", "speed MAE (base / hold)", "steer MAE (base)", "gain v / str"
    ));
    let groups = m
        .by_scenario
        .iter()
        .map(|(k, g)| (format!("scenario {k}"), g))
        .chain(m.by_maneuver.iter().map(|(k, g)| (format!("maneuver {k}"), g)));
    for (name, g) in groups {
        s.push_str(&format!(
            "{:<24} {:>7} {:>7.1}% ({:>5.1}%) {:>9.3} ({:>6.3} / {:>6.3}) {:>10.4} ({:>7.4}) {:>5.2} / {:>4.2}\n",
            name,
            g.records,
            100.0 * g.maneuver_accuracy,
            100.0 * g.baseline_maneuver_accuracy,
            g.speed_mae_mps,
            g.baseline_speed_mae_mps,
            g.hold_speed_mae_mps,
            g.steer_mae,
            g.baseline_steer_mae,
            g.speed_gain,
            g.steer_gain
        ));
    }
    s.push_str(&confusion_table(&m.confusion));
    s
}

/// The confusion counts as a matrix: a row per expert maneuver, a column
/// per answer, the row's accuracy last (nothing for files without counts).
fn confusion_table(c: &BTreeMap<String, BTreeMap<String, usize>>) -> String {
    if c.is_empty() {
        return String::new();
    }
    let answers: std::collections::BTreeSet<&String> = c.values().flat_map(|r| r.keys()).collect();
    let mut s = format!("{:<24}", "expert \\ answered");
    for a in &answers {
        s.push_str(&format!(" {a:>12}"));
    }
    s.push_str(&format!(" {:>8}\n", "right"));
    for (expert, row) in c {
        s.push_str(&format!("{expert:<24}"));
        for a in &answers {
            s.push_str(&format!(" {:>12}", row.get(*a).copied().unwrap_or(0)));
        }
        let total = row.values().sum::<usize>().max(1);
        let right = row.get(expert).copied().unwrap_or(0);
        s.push_str(&format!(" {:>7.1}%\n", 100.0 * right as f64 / total as f64));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_puts_the_baselines_figures_beside_the_models() {
        let mut t = Tally::default();
        // The model right with no error, the baseline wrong and off by 2 m/s and 0.01.
        // Its answers carry half the expert's speed change and steering
        // residual in the first decision; nothing changes in the second.
        t.add((true, 0.0, 0.0), (false, 2.0, 0.01), 1.0, [(1.0, 2.0), (0.005, 0.01)]);
        t.add((true, 0.0, 0.0), (true, 2.0, 0.01), 3.0, [(0.0, 0.0), (0.0, 0.0)]);
        let overall = t.group();
        let m = SftMetrics {
            records: 2,
            maneuver_accuracy: overall.maneuver_accuracy,
            macro_maneuver_accuracy: 1.0,
            control_token_accuracy: 1.0,
            speed_mae_mps: overall.speed_mae_mps,
            steer_mae: overall.steer_mae,
            reason_accuracy: 1.0,
            perplexity: 1.0,
            unparsed: 0,
            mean_prompt_tokens: 1.0,
            mean_answer_tokens: 1.0,
            latency_p50_ms: 1.0,
            latency_p99_ms: 1.0,
            overall,
            baseline_macro_maneuver_accuracy: 0.5,
            by_maneuver: BTreeMap::new(),
            by_scenario: BTreeMap::new(),
            confusion: [
                ("brake", vec![("brake", 1), ("follow", 3)]),
                ("follow", vec![("follow", 9), ("unparsed", 1)]),
            ]
            .into_iter()
            .map(|(e, r)| (e.to_string(), r.into_iter().map(|(a, n)| (a.to_string(), n)).collect()))
            .collect(),
            timing_tolerant_macro_maneuver_accuracy: 0.75,
            baseline_timing_tolerant_macro_maneuver_accuracy: 0.25,
            timing_tolerant_by_maneuver: BTreeMap::from([("brake".to_string(), 0.5)]),
            baseline_timing_tolerant_by_maneuver: BTreeMap::from([("brake".to_string(), 0.25)]),
        };
        let s = table(&m);
        // Each expert maneuver's row: its answers in every column, then the share right.
        let row = |name: &str| {
            s.lines()
                .find(|l| l.starts_with(name))
                .unwrap()
                .split_whitespace()
                .collect::<Vec<_>>()
        };
        assert_eq!(row("brake"), ["brake", "1", "3", "0", "25.0%"], "{s}");
        assert_eq!(row("follow"), ["follow", "0", "9", "1", "90.0%"], "{s}");
        assert!(s.contains("100.0 % (baseline 50.0 %)"), "{s}");
        assert!(s.contains("75.0 % (baseline 25.0 %)"), "{s}");
        assert!(s.contains("brake 50.0 % (25.0 %)"), "{s}");
        assert!(s.contains("0.000 m/s (baseline 2.000, holding the speed 2.000)"), "{s}");
        assert!(s.contains("0.0000 (baseline 0.0100)"), "{s}");
        assert!(s.contains("speed 0.50, steering 0.50"), "{s}");
        assert_eq!(Tally::default().group().speed_gain, 0.0, "no change anywhere: no gain");
    }

    #[test]
    fn timing_tolerance_forgives_a_late_boundary_but_not_a_wrong_maneuver() {
        use Maneuver::{Brake, ChangeLeft, Follow};
        // The expert brakes at steps 3-5 of episode 0; the answer brakes
        // at 5-7 (two late) and once changes lanes, which the expert never
        // does. Episode 1's step 4 follows: another episode's brake is no
        // excuse.
        let expert = |s: u32| if (3..=5).contains(&s) { Brake } else { Follow };
        let answer = |s: u32| match s {
            5..=7 => Brake,
            9 => ChangeLeft,
            _ => Follow,
        };
        let mut d: Vec<Timed> = (0..12).map(|s| (0, s, expert(s), Some(answer(s)))).collect();
        d.push((1, 4, Follow, Some(Brake)));
        let strict = timing_tolerant(&d, 0);
        assert_eq!(strict["brake"], 1.0 / 3.0);
        assert_eq!(strict["follow"], 6.0 / 10.0);
        let tolerant = timing_tolerant(&d, TIMING_TOLERANCE_STEPS);
        assert_eq!(tolerant["brake"], 1.0);
        // Steps 6 and 7 brake within 3 of the expert's 5; 9 and episode 1's 4 stay wrong.
        assert_eq!(tolerant["follow"], 8.0 / 10.0);
        // An unparsed answer is never right.
        assert_eq!(timing_tolerant(&[(0, 0, Follow, None)], 3)["follow"], 0.0);
    }
}
