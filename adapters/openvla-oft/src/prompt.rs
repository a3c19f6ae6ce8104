//! The OFT token sequence, on top of the Prismatic prompt (`ecovla_nn::openvla::prompt`):
//!
//! ```text
//! [BOS, t1 … tn]                                     the Prismatic prompt
//!   → "▁" appended unless already last              [BOS, t1 … tn, ▁]      P = n + 1
//!   → 56 placeholders (id 1) and STOP (id 2)          [… , 1 × A·K, 2]
//! ```
//! The placeholder and STOP ids are the constants `predict_action` uses (1 and
//! `STOP_INDEX = 2`, `moojink/openvla-oft: prismatic/vla/constants.py`); the placeholders'
//! embeddings are zeroed later, STOP keeps its own.

use std::path::Path;

use ecovla_nn::openvla::PrismaticPrompt;
use ecovla_nn::LoadError;

use crate::error::OftError;

/// Id of each action placeholder (`torch.ones(...)` in `_prepare_input_for_action_prediction`).
pub const ACTION_PLACEHOLDER_ID: i64 = 1;
/// `STOP_INDEX` in `prismatic/vla/constants.py`.
pub const STOP_INDEX: i64 = 2;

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

/// Tokenizes instructions into OFT's sequence.
pub struct PromptBuilder {
    prompt: PrismaticPrompt,
    action_tokens: usize,
}

impl PromptBuilder {
    pub fn new(
        tokenizer: tokenizers::Tokenizer,
        file: &Path,
        action_tokens: usize,
    ) -> Result<Self, OftError> {
        Ok(Self {
            prompt: PrismaticPrompt::new(tokenizer, file)?,
            action_tokens,
        })
    }

    /// The id of `▁`.
    pub fn space_id(&self) -> i64 {
        self.prompt.space_id()
    }

    pub fn vocab_size(&self) -> usize {
        self.prompt.vocab_size()
    }

    /// The prompt's ids as the HF tokenizer gives them (`add_special_tokens=True`).
    pub fn encode_text(&self, text: &str) -> Result<Vec<i64>, OftError> {
        Ok(self.prompt.encode_text(text)?)
    }

    /// The whole sequence for `instruction`.
    pub fn tokens(&self, instruction: &str) -> Result<PromptTokens, OftError> {
        let mut ids = self.prompt.encode_instruction(instruction)?;
        if ids.last() != Some(&self.space_id()) {
            ids.push(self.space_id());
        }
        if ids.len() < 2 {
            return Err(LoadError::Tokenizer {
                file: self.prompt.file().to_path_buf(),
                detail: "the prompt tokenized to fewer than two tokens".into(),
            }
            .into());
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
