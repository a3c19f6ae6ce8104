//! The OFT prompt and token sequence (`vla-architectures.md` §1.3, §1.4 step 1):
//!
//! ```text
//! "In: What action should the robot take to {instruction.lower()}?\nOut:"
//!   → tokenizer.json with its post-processor (BOS)  [BOS, t1 … tn]
//!   → "▁" appended unless already last              [BOS, t1 … tn, ▁]      P = n + 1
//!   → 56 placeholders (id 1) and STOP (id 2)          [… , 1 × A·K, 2]
//! ```
//! `▁` is looked up in the vocabulary (29871 for the real Llama-2 tokenizer). The
//! placeholder and STOP ids are the constants `predict_action` uses (1 and
//! `STOP_INDEX = 2`); the placeholders' embeddings are zeroed later, STOP keeps its own.

use std::path::{Path, PathBuf};

use crate::error::OftError;

/// Id of each action placeholder (`torch.ones(...)` in `_prepare_input_for_action_prediction`).
pub const ACTION_PLACEHOLDER_ID: i64 = 1;
/// `STOP_INDEX` in `prismatic/vla/constants.py`.
pub const STOP_INDEX: i64 = 2;
/// The SentencePiece word-boundary token `predict_action` appends (id 29871 in Llama-2).
pub const SPACE_TOKEN: &str = "\u{2581}";

/// The instruction wrapped the way `get_vla_action` does.
pub fn prompt_text(instruction: &str) -> String {
    format!(
        "In: What action should the robot take to {}?\nOut:",
        instruction.to_lowercase()
    )
}

/// The token sequence of one step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTokens {
    /// `[BOS, t1 … tn, ▁, placeholder × action_tokens, STOP]`.
    pub ids: Vec<i64>,
    /// `NUM_PROMPT_TOKENS`: every prompt token except the first (BOS), `▁` included.
    pub prompt_len: usize,
    /// `ACTION_DIM · NUM_ACTIONS_CHUNK`.
    pub action_tokens: usize,
}

impl PromptTokens {
    /// Indices into `ids` of the zeroed action placeholders.
    pub fn action_range(&self) -> std::ops::Range<usize> {
        1 + self.prompt_len..1 + self.prompt_len + self.action_tokens
    }
}

/// Tokenizes instructions with the checkpoint's `tokenizer.json`.
pub struct PromptBuilder {
    tokenizer: tokenizers::Tokenizer,
    file: PathBuf,
    space_id: i64,
    action_tokens: usize,
}

impl PromptBuilder {
    pub fn new(
        tokenizer: tokenizers::Tokenizer,
        file: &Path,
        action_tokens: usize,
    ) -> Result<Self, OftError> {
        let space_id = tokenizer
            .token_to_id(SPACE_TOKEN)
            .ok_or_else(|| OftError::Tokenizer {
                file: file.to_path_buf(),
                detail: format!(
                    "the vocabulary has no single-character \"{SPACE_TOKEN}\" token (Llama-2: 29871), \
                     which OFT appends to every prompt"
                ),
            })? as i64;
        Ok(Self {
            tokenizer,
            file: file.to_path_buf(),
            space_id,
            action_tokens,
        })
    }

    /// The id of `▁`.
    pub fn space_id(&self) -> i64 {
        self.space_id
    }

    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    /// The prompt's ids as the HF tokenizer gives them (`add_special_tokens=True`).
    pub fn encode_text(&self, text: &str) -> Result<Vec<i64>, OftError> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| OftError::Tokenizer {
                file: self.file.clone(),
                detail: format!("encoding {text:?}: {e}"),
            })?;
        Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
    }

    /// The whole sequence for `instruction`.
    pub fn tokens(&self, instruction: &str) -> Result<PromptTokens, OftError> {
        let mut ids = self.encode_text(&prompt_text(instruction))?;
        if ids.last() != Some(&self.space_id) {
            ids.push(self.space_id);
        }
        if ids.len() < 2 {
            return Err(OftError::Tokenizer {
                file: self.file.clone(),
                detail: "the prompt tokenized to fewer than two tokens".into(),
            });
        }
        let prompt_len = ids.len() - 1;
        ids.extend(std::iter::repeat_n(
            ACTION_PLACEHOLDER_ID,
            self.action_tokens,
        ));
        ids.push(STOP_INDEX);
        Ok(PromptTokens {
            ids,
            prompt_len,
            action_tokens: self.action_tokens,
        })
    }
}
