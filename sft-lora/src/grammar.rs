//! Constrained decoding: at every step only the tokens the answer grammar
//! allows may be chosen, so every generated answer parses:
//!
//!   speed token, maneuver token, steering token, one of the reason texts
//!   (token by token, following a trie of their tokenisations), end token.
//!
//! A decode may start with maneuvers ruled out (`Grammar::start`): the
//! agent rules out the lane changes the road does not have room for (no
//! lane to the left of the leftmost one), which the expert never labels.
//!
//! The maneuver and the reason are categories: decoding takes the most
//! likely allowed token. The speed and steering tokens are ordered bins of
//! one number. The speed is read as the **mean** by default
//! (`SpeedDecoding::Mean`: the bin nearest the distribution's expected
//! speed change, what HL-Gauss regression reads out), which a minority of
//! mass on hard braking moves; the steering, and the speed with
//! `SpeedDecoding::Median`, as the **median** bin, the choice that minimises
//! the expected absolute error. The mode would do neither: when the model is
//! unsure, it falls on the single most frequent bin (steering 0, speed
//! unchanged) even though most of the mass lies to one side of it.

use dataset_gen::sim::expert::{Maneuver, Reason};
use serde::{Deserialize, Serialize};

use crate::control::{maneuver_token, speed_token, steer_token, CONTROL_TOKENS, END, MANEUVER_AT, SPEED_AT, STEER_AT};
use crate::error::Result;
use crate::tokenizer::TextTokenizer;

/// The longest answer the grammar allows is far shorter than this.
pub const MAX_ANSWER: usize = 64;

/// How the speed token is read from the model's distribution over its bins.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpeedDecoding {
    /// The median bin (the least expected absolute error).
    Median,
    /// The bin nearest the expected speed change: the default since it
    /// drove better on the quick bundle (deploy's README).
    #[default]
    Mean,
}

#[derive(Debug, Clone)]
pub struct Grammar {
    maneuvers: Vec<u32>,
    /// The logit adjustment added to each of `maneuvers` (the spec's
    /// `maneuver_bias`; 0 without one).
    maneuver_bias: Vec<f32>,
    speeds: Vec<u32>,
    /// The speed change each of `speeds` stands for [m/s].
    speed_values: Vec<f64>,
    speed_decoding: SpeedDecoding,
    /// The factor on the speed change read out before it is rounded to a
    /// bin (`Grammar::set_speed_gain`; 1: the read-out itself).
    speed_gain: f64,
    steers: Vec<u32>,
    /// Token ids of " <reason text>" for every reason.
    reasons: Vec<Vec<u32>>,
    end: u32,
}

/// Where a decode stands in the grammar.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct State {
    /// Control tokens emitted (0..=CONTROL_TOKENS), then the reason tokens so far.
    controls: usize,
    reason: Vec<u32>,
    /// Maneuver tokens ruled out at the maneuver's step.
    excluded: Vec<u32>,
    pub done: bool,
}

/// The lane changes a road of `lanes` lanes has no room for from `lane`
/// (lane 0 is the rightmost; "left" is towards higher indices).
pub fn infeasible_maneuvers(lane: usize, lanes: usize) -> Vec<Maneuver> {
    let mut v = Vec::new();
    if lane + 1 >= lanes {
        v.push(Maneuver::ChangeLeft);
    }
    if lane == 0 {
        v.push(Maneuver::ChangeRight);
    }
    v
}

impl Grammar {
    /// The grammar of `tk`'s control spec.
    pub fn new(tk: &TextTokenizer) -> Result<Self> {
        let spec = &tk.spec;
        Ok(Self {
            maneuvers: Maneuver::ALL.iter().map(|&m| tk.id(&maneuver_token(m))).collect(),
            maneuver_bias: Maneuver::ALL
                .iter()
                .map(|&m| spec.maneuver_bias.map_or(0.0, |b| b.get(m) as f32))
                .collect(),
            speeds: (0..spec.speed.bins).map(|b| tk.id(&speed_token(b))).collect(),
            speed_values: (0..spec.speed.bins).map(|b| spec.speed.value(b)).collect(),
            speed_decoding: SpeedDecoding::default(),
            speed_gain: 1.0,
            steers: (0..spec.steer.bins).map(|b| tk.id(&steer_token(b))).collect(),
            reasons: Reason::ALL
                .iter()
                .map(|r| tk.encode(&format!(" {}", r.text())))
                .collect::<Result<_>>()?,
            end: tk.id(END),
        })
    }

    /// Reads the speed token by `d` from now on.
    pub fn set_speed_decoding(&mut self, d: SpeedDecoding) {
        self.speed_decoding = d;
    }

    /// Scales the speed change read out by `gain` before rounding it to the
    /// nearest bin from now on: a post-hoc recalibration of a read-out that
    /// carries only part of the expert's changes (`sft-lora train`'s speed
    /// gain). 1 (the default) leaves every answer as it was.
    pub fn set_speed_gain(&mut self, gain: f64) {
        self.speed_gain = gain;
    }

    /// The start of a decode with `excluded` maneuvers ruled out (at least
    /// one maneuver always stays allowed).
    pub fn start(&self, excluded: &[Maneuver]) -> State {
        let mut ids: Vec<u32> = Maneuver::ALL
            .iter()
            .zip(&self.maneuvers)
            .filter(|(m, _)| excluded.contains(m))
            .map(|(_, &t)| t)
            .collect();
        if ids.len() == self.maneuvers.len() {
            ids.clear();
        }
        State {
            excluded: ids,
            ..State::default()
        }
    }

    /// Token ids allowed next (empty once done).
    pub fn allowed(&self, s: &State) -> Vec<u32> {
        if s.done {
            return Vec::new();
        }
        match s.controls {
            SPEED_AT => self.speeds.clone(),
            MANEUVER_AT => self
                .maneuvers
                .iter()
                .copied()
                .filter(|t| !s.excluded.contains(t))
                .collect(),
            STEER_AT => self.steers.clone(),
            _ => {
                let n = s.reason.len();
                let mut next: Vec<u32> = self
                    .reasons
                    .iter()
                    .filter(|r| r.len() > n && r[..n] == s.reason[..])
                    .map(|r| r[n])
                    .collect();
                if self.reasons.iter().any(|r| r[..] == s.reason[..]) {
                    next.push(self.end);
                }
                next.sort_unstable();
                next.dedup();
                next
            }
        }
    }

    /// The state after `token`; None when the grammar does not allow it.
    pub fn advance(&self, s: &State, token: u32) -> Option<State> {
        if !self.allowed(s).contains(&token) {
            return None;
        }
        let mut n = s.clone();
        if n.controls < CONTROL_TOKENS {
            n.controls += 1;
        } else if token == self.end {
            n.done = true;
        } else {
            n.reason.push(token);
        }
        Some(n)
    }

    /// The tokens the grammar forces from `s` to the end (the rest of a
    /// reason once only one reason fits its prefix, and the end token), or
    /// None when a choice is still open before the end.
    pub fn forced_tail(&self, s: &State) -> Option<Vec<u32>> {
        let (mut s, mut tail) = (s.clone(), Vec::new());
        while !s.done {
            let [only] = self.allowed(&s)[..] else {
                return None;
            };
            s = self.advance(&s, only).expect("an allowed token");
            tail.push(only);
        }
        Some(tail)
    }

    /// Greedy decoding under the grammar from the logits after the prompt:
    /// each token is the most likely one allowed; `next(token)` feeds it to
    /// the model and returns the following logits. Returns the answer's
    /// tokens, the end token included. Once the grammar forces the rest of
    /// the answer (`forced_tail`), no logits can change it, so the model is
    /// not run for it: the answer is the same as feeding every token, with
    /// fewer forward passes (typically the rest of the reason's words).
    pub fn decode(&self, logits: Vec<f32>, next: impl FnMut(u32) -> Vec<f32>) -> Vec<u32> {
        self.decode_from(State::default(), logits, next)
    }

    /// `decode` from `state` (a `start` with maneuvers ruled out).
    pub fn decode_from(
        &self,
        mut state: State,
        mut logits: Vec<f32>,
        mut next: impl FnMut(u32) -> Vec<f32>,
    ) -> Vec<u32> {
        let mut answer = Vec::new();
        while !state.done && answer.len() < MAX_ANSWER {
            let Some(token) = self.pick(&state, &logits) else {
                break;
            };
            state = self.advance(&state, token).expect("picked tokens are allowed");
            answer.push(token);
            if let Some(tail) = self.forced_tail(&state) {
                answer.extend(tail);
                break;
            }
            logits = next(token);
        }
        answer
    }

    /// The next token: the median bin of the softmax over the allowed ones
    /// for the speed and steering tokens (their bins in order), else the
    /// allowed token with the highest logit (the maneuver's with the
    /// spec's logit adjustment added).
    pub fn pick(&self, s: &State, logits: &[f32]) -> Option<u32> {
        if !s.done {
            match s.controls {
                MANEUVER_AT => {
                    let adjusted = |t: u32| {
                        let i = self.maneuvers.iter().position(|&m| m == t).expect("a maneuver token");
                        logits[t as usize] + self.maneuver_bias[i]
                    };
                    return self
                        .allowed(s)
                        .into_iter()
                        .max_by(|&a, &b| adjusted(a).total_cmp(&adjusted(b)));
                }
                SPEED_AT => {
                    let p = weights(&self.speeds, logits);
                    let change = match self.speed_decoding {
                        SpeedDecoding::Mean => mean(&p, &self.speed_values),
                        SpeedDecoding::Median => self.speed_values[median_index(&p)],
                    };
                    return nearest(&self.speeds, &self.speed_values, change * self.speed_gain);
                }
                STEER_AT => return median(&self.steers, logits),
                _ => {}
            }
        }
        self.allowed(s)
            .into_iter()
            .max_by(|&a, &b| logits[a as usize].total_cmp(&logits[b as usize]))
    }
}

/// The unnormalised softmax of `bins`' logits.
fn weights(bins: &[u32], logits: &[f32]) -> Vec<f64> {
    let max = bins
        .iter()
        .map(|&t| logits[t as usize])
        .fold(f32::NEG_INFINITY, f32::max);
    bins.iter()
        .map(|&t| ((logits[t as usize] - max) as f64).exp())
        .collect()
}

/// The softmax-weighted mean of `values` (one per bin) under weights `p`.
fn mean(p: &[f64], values: &[f64]) -> f64 {
    p.iter().zip(values).map(|(q, v)| q * v).sum::<f64>() / p.iter().sum::<f64>()
}

/// The one of `bins` whose value is nearest `x`.
fn nearest(bins: &[u32], values: &[f64], x: f64) -> Option<u32> {
    bins.iter()
        .zip(values)
        .min_by(|a, b| (a.1 - x).abs().total_cmp(&(b.1 - x).abs()))
        .map(|(&t, _)| t)
}

/// The index at which the cumulative sum of the weights `p` reaches one half.
fn median_index(p: &[f64]) -> usize {
    let half = 0.5 * p.iter().sum::<f64>();
    let mut acc = 0.0;
    for (i, &q) in p.iter().enumerate() {
        acc += q;
        if acc >= half {
            return i;
        }
    }
    p.len().saturating_sub(1)
}

/// The first of `bins` (in order) at which the cumulative softmax of their
/// logits reaches one half.
fn median(bins: &[u32], logits: &[f32]) -> Option<u32> {
    bins.get(median_index(&weights(bins, logits))).copied()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlSpec;
    use rand::{Rng, SeedableRng};

    #[test]
    fn decoding_random_logits_always_parses() {
        let space = ControlSpec::default();
        let texts: Vec<String> = Reason::ALL.iter().map(|r| format!("scene {}", r.text())).collect();
        let tk = TextTokenizer::train(texts.iter().cycle().take(400), 700, &space).unwrap();
        let g = Grammar::new(&tk).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let vocab = tk.vocab_size();
        for _ in 0..300 {
            let mut s = State::default();
            let mut ids = Vec::new();
            while !s.done {
                let logits: Vec<f32> = (0..vocab).map(|_| rng.random_range(-5.0..5.0)).collect();
                let t = g.pick(&s, &logits).expect("the grammar always allows a token");
                s = g.advance(&s, t).expect("picked tokens are allowed");
                ids.push(t);
                assert!(ids.len() < 64, "decode did not end");
            }
            let text = tk.decode(&ids).unwrap();
            space.parse(&text).unwrap_or_else(|e| panic!("{e}"));
        }
        // The shared greedy loop over random logits ends in a parsable answer too.
        let mut random = || (0..vocab).map(|_| rng.random_range(-5.0..5.0)).collect::<Vec<f32>>();
        for _ in 0..100 {
            let first = random();
            let ids = g.decode(first, |_| random());
            assert_eq!(*ids.last().unwrap(), tk.id(END));
            space.parse(&tk.decode(&ids).unwrap()).unwrap_or_else(|e| panic!("{e}"));
        }
        // Skipping the forced tail changes no answer: a loop that runs the
        // model after every token, over the same logits at each step, gives
        // the same tokens, and the skip saves passes.
        let logits_at = |answer: u64, step: u64| -> Vec<f32> {
            let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(1000 * answer + step);
            (0..vocab).map(|_| r.random_range(-5.0..5.0)).collect()
        };
        let mut saved = 0;
        for i in 0..100 {
            let mut passes = 0;
            let fast = g.decode(logits_at(i, 0), |_| {
                passes += 1;
                logits_at(i, passes)
            });
            let (mut s, mut slow) = (State::default(), Vec::new());
            while !s.done {
                let t = g.pick(&s, &logits_at(i, slow.len() as u64)).unwrap();
                s = g.advance(&s, t).unwrap();
                slow.push(t);
            }
            assert_eq!(fast, slow);
            saved += slow.len() - 1 - passes as usize;
        }
        assert!(saved >= 100, "saved {saved} passes");
        // The bins' median, not their mode: 0.4 on bin 2, 0.3 each on bins 5 and 6.
        let mut logits = vec![f32::NEG_INFINITY; vocab];
        for (b, p) in [(2, 0.4f32), (5, 0.3), (6, 0.3)] {
            logits[tk.id(&speed_token(b)) as usize] = p.ln();
        }
        let mut by_median = g.clone();
        by_median.set_speed_decoding(SpeedDecoding::Median);
        assert_eq!(by_median.pick(&State::default(), &logits), Some(tk.id(&speed_token(5))));
        // Their mean (the default): the bin nearest 0.4 v(2) + 0.3 v(5) + 0.3 v(6).
        let v = |b: usize| space.speed.value(b);
        let mean = 0.4 * v(2) + 0.3 * v(5) + 0.3 * v(6);
        let nearest = (0..space.speed.bins)
            .min_by(|&a, &b| (v(a) - mean).abs().total_cmp(&(v(b) - mean).abs()))
            .unwrap();
        assert!(nearest != 5 && (2..6).contains(&nearest), "{nearest}");
        assert_eq!(g.pick(&State::default(), &logits), Some(tk.id(&speed_token(nearest))));
        // A gain scales the read-out before the rounding: 1.5 x the mean,
        // and the median bin's value 1.5 x, each to its nearest bin.
        let nearest_to = |x: f64| {
            (0..space.speed.bins)
                .min_by(|&a, &b| (v(a) - x).abs().total_cmp(&(v(b) - x).abs()))
                .unwrap()
        };
        let (mut scaled, mut scaled_median) = (g.clone(), by_median.clone());
        scaled.set_speed_gain(1.5);
        scaled_median.set_speed_gain(1.5);
        let (at_mean, at_median) = (nearest_to(1.5 * mean), nearest_to(1.5 * v(5)));
        assert!(at_mean != nearest && at_median != 5, "{at_mean} {at_median}");
        assert_eq!(
            scaled.pick(&State::default(), &logits),
            Some(tk.id(&speed_token(at_mean)))
        );
        assert_eq!(
            scaled_median.pick(&State::default(), &logits),
            Some(tk.id(&speed_token(at_median)))
        );
        // A token outside the grammar is refused.
        assert!(g.advance(&State::default(), tk.id("<|m_follow|>")).is_none());
    }

    #[test]
    fn ruled_out_maneuvers_are_never_chosen() {
        assert_eq!(infeasible_maneuvers(0, 3), vec![Maneuver::ChangeRight]);
        assert_eq!(infeasible_maneuvers(1, 3), vec![]);
        assert_eq!(infeasible_maneuvers(2, 3), vec![Maneuver::ChangeLeft]);
        assert_eq!(
            infeasible_maneuvers(0, 1),
            vec![Maneuver::ChangeLeft, Maneuver::ChangeRight]
        );
        let space = ControlSpec::default();
        let texts: Vec<String> = Reason::ALL.iter().map(|r| format!("scene {}", r.text())).collect();
        let tk = TextTokenizer::train(texts.iter().cycle().take(400), 700, &space).unwrap();
        let g = Grammar::new(&tk).unwrap();
        // The model prefers changing left; in the leftmost lane it cannot.
        let mut logits = vec![0.0f32; tk.vocab_size()];
        logits[tk.id("<|m_change_left|>") as usize] = 9.0;
        logits[tk.id("<|m_follow|>") as usize] = 1.0;
        let free = g.decode(vec![0.0; tk.vocab_size()], |_| logits.clone());
        assert_eq!(free[MANEUVER_AT], tk.id("<|m_change_left|>"));
        let start = g.start(&infeasible_maneuvers(2, 3));
        let masked = g.decode_from(start, vec![0.0; tk.vocab_size()], |_| logits.clone());
        assert_eq!(masked[MANEUVER_AT], tk.id("<|m_follow|>"));
        // Ruling out every maneuver rules out none.
        assert_eq!(g.start(&Maneuver::ALL), State::default());
    }

    #[test]
    fn the_spec_s_maneuver_bias_moves_the_maneuver_s_argmax_only() {
        let texts: Vec<String> = Reason::ALL.iter().map(|r| format!("scene {}", r.text())).collect();
        let plain = ControlSpec::default();
        let tk = TextTokenizer::train(texts.iter().cycle().take(400), 700, &plain).unwrap();
        let mut biased = tk.clone();
        biased.spec.maneuver_bias = Some(crate::adjust::ManeuverBias {
            brake: 1.5,
            ..Default::default()
        });
        let mut logits = vec![0.0f32; tk.vocab_size()];
        logits[tk.id("<|m_follow|>") as usize] = 2.0;
        logits[tk.id("<|m_brake|>") as usize] = 1.0;
        logits[tk.id(&speed_token(40)) as usize] = 9.0;
        let decode = |tk: &TextTokenizer| Grammar::new(tk).unwrap().decode(logits.clone(), |_| logits.clone());
        let (a, b) = (decode(&tk), decode(&biased));
        assert_eq!(a[MANEUVER_AT], tk.id("<|m_follow|>"));
        assert_eq!(b[MANEUVER_AT], tk.id("<|m_brake|>"));
        // The speed bin and everything else come from the same logits.
        assert_eq!(a[SPEED_AT], b[SPEED_AT]);
        assert_eq!(a[STEER_AT], b[STEER_AT]);
    }
}
