//! The built-in tokenizer: byte-level BPE (GPT-2 / Qwen style) trained with
//! the `tokenizers` crate on scene and answer text, with the chat and control
//! tokens as special tokens so each is always one id. Digits are split one
//! per token before BPE (as Qwen2 and Llama do): a number is read digit by
//! digit through ten well-trained embeddings instead of hundreds of merged
//! chunks ("22", ".05", "0017") that each need data of their own to carry
//! a magnitude. Saved as the usual `tokenizer.json`, so other tools load it.

use std::path::Path;

use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::{BpeTrainerBuilder, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::{AddedToken, Tokenizer};

use crate::control::ControlSpec;
use crate::error::{Error, Result};

pub const PAD: &str = "<|pad|>";
pub const BOS: &str = "<|bos|>";
pub const EOS: &str = "<|eos|>";
pub const SYSTEM: &str = "<|system|>";
pub const USER: &str = "<|user|>";
pub const ASSISTANT: &str = "<|assistant|>";
/// The tokenizer's file in a model directory.
pub const TOKENIZER: &str = "tokenizer.json";
/// Changes whenever the way the tokenizer is built does (the base model's
/// stage reruns).
pub const TOKENIZER_VERSION: u32 = 2;

/// Every special token: chat tokens first (pad = 0), then the control tokens.
pub fn special_tokens(space: &ControlSpec) -> Vec<String> {
    let mut v: Vec<String> = [PAD, BOS, EOS, SYSTEM, USER, ASSISTANT]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend(space.special_tokens());
    v
}

/// A tokenizer checked to hold every special token of its control spec as
/// a single id, with that spec.
#[derive(Clone)]
pub struct TextTokenizer {
    pub inner: Tokenizer,
    /// The control tokens it holds (the model directory's `control.json`).
    pub spec: ControlSpec,
}

impl std::fmt::Debug for TextTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TextTokenizer({} ids)", self.vocab_size())
    }
}

fn tk_err(e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("tokenizer: {e}"))
}

impl TextTokenizer {
    /// Trains a byte-level BPE of `vocab_size` ids on `texts`.
    pub fn train<I, S>(texts: I, vocab_size: usize, space: &ControlSpec) -> Result<Self>
    where
        I: Iterator<Item = S> + Send,
        S: AsRef<str> + Send,
    {
        let specials: Vec<AddedToken> = special_tokens(space)
            .into_iter()
            .map(|t| AddedToken::from(t, true))
            .collect();
        let mut trainer: TrainerWrapper = BpeTrainerBuilder::new()
            .show_progress(false)
            .vocab_size(vocab_size)
            .min_frequency(2)
            .special_tokens(specials)
            .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
            .build()
            .into();
        let mut tk = Tokenizer::new(BPE::default());
        tk.with_pre_tokenizer(Some(Sequence::new(vec![
            Digits::new(true).into(),
            ByteLevel::new(false, true, true).into(),
        ])));
        tk.with_decoder(Some(ByteLevelDecoder::default()));
        tk.train(&mut trainer, texts).map_err(tk_err)?;
        Self::checked(tk, space, Path::new("(trained)"))
    }

    /// Loads a model directory's `tokenizer.json` with its `control.json`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        Self::load(&dir.join(TOKENIZER), &ControlSpec::load(dir)?)
    }

    /// Saves `tokenizer.json` and `control.json` into `dir`.
    pub fn save_dir(&self, dir: &Path) -> Result<()> {
        self.save(&dir.join(TOKENIZER))?;
        self.spec.save(dir)
    }

    /// Loads `tokenizer.json`; fails naming the first special token it lacks.
    pub fn load(path: &Path, space: &ControlSpec) -> Result<Self> {
        let tk = Tokenizer::from_file(path).map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
        Self::checked(tk, space, path)
    }

    fn checked(tk: Tokenizer, space: &ControlSpec, path: &Path) -> Result<Self> {
        for t in special_tokens(space) {
            let single = tk
                .encode(t.as_str(), false)
                .map(|e| e.get_ids().len() == 1)
                .unwrap_or(false);
            if tk.token_to_id(&t).is_none() || !single {
                return Err(Error::Invalid(format!(
                    "{}: the tokenizer has no special token `{t}` (the control and chat tokens must each be one id)",
                    path.display()
                )));
            }
        }
        Ok(Self {
            inner: tk,
            spec: *space,
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = self.inner.to_string(true).map_err(tk_err)?;
        bevpilot_core::io::write_atomic(path, json.as_bytes())?;
        Ok(())
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Id of a special token (present by construction).
    pub fn id(&self, token: &str) -> u32 {
        self.inner
            .token_to_id(token)
            .unwrap_or_else(|| panic!("special token {token} checked at load"))
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self.inner.encode(text, false).map_err(tk_err)?.get_ids().to_vec())
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.inner.decode(ids, false).map_err(tk_err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corpus() -> Vec<String> {
        (0..200)
            .map(|i| {
                format!(
                    "scene v1\ntask: follow\nego: speed {}.{} accel +0.{}\n",
                    20 + i % 7,
                    i % 10,
                    i % 9
                )
            })
            .collect()
    }

    #[test]
    fn trained_tokenizer_round_trips_and_keeps_control_tokens_whole() {
        let space = ControlSpec::default();
        let tk = TextTokenizer::train(corpus().into_iter(), 600, &space).unwrap();
        let text = "scene v1\ntask: follow\n<|spd_068|><|m_follow|><|str_056|> following the lead vehicle<|end|>";
        let ids = tk.encode(text).unwrap();
        assert_eq!(tk.decode(&ids).unwrap(), text);
        assert!(ids.contains(&tk.id("<|spd_068|>")) && ids.contains(&tk.id("<|end|>")));
        assert_eq!(tk.id(PAD), 0);
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        tk.save(&dir.join("tokenizer.json")).unwrap();
        let back = TextTokenizer::load(&dir.join("tokenizer.json"), &space).unwrap();
        assert_eq!(back.encode(text).unwrap(), ids);
        // Numbers are read digit by digit, however often they occur.
        let number = tk.encode("speed 22.6").unwrap();
        let pieces: Vec<String> = number.iter().map(|&i| tk.decode(&[i]).unwrap()).collect();
        let digits: Vec<&str> = pieces
            .iter()
            .map(|p| p.trim())
            .filter(|p| p.chars().any(|c| c.is_ascii_digit()))
            .collect();
        assert_eq!(digits, ["2", "2", "6"], "{pieces:?}");
    }

    #[test]
    fn a_tokenizer_without_the_control_tokens_is_refused() {
        let mut small = ControlSpec::default();
        small.speed.bins = 3;
        let tk = TextTokenizer::train(corpus().into_iter(), 400, &small).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let path = dir.join("tokenizer.json");
        tk.save(&path).unwrap();
        let err = TextTokenizer::load(&path, &ControlSpec::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("tokenizer.json") && err.contains("<|spd_003|>"), "{err}");
    }
}
