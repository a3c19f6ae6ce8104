//! The Prismatic / OpenVLA prompt, shared by OpenVLA-OFT and CogACT:
//!
//! ```text
//! "In: What action should the robot take to {instruction.lower()}?\nOut:"
//!   → tokenizer.json with its post-processor (BOS)       [BOS, t1 … tn]
//! ```
//! Each model then appends its own tail: OFT the word-boundary token `▁` (unless already
//! last), its action placeholders and STOP; CogACT `[▁, </s>]`, the `</s>` being the
//! cognition token. `▁` is looked up in the vocabulary (29871 in the real Llama-2
//! tokenizer).

use std::path::{Path, PathBuf};

use crate::files::LoadError;

/// The SentencePiece word-boundary token the OpenVLA family appends (id 29871 in Llama-2).
pub const SPACE_TOKEN: &str = "\u{2581}";

/// The instruction wrapped the way `get_vla_action` / `predict_action` do.
pub fn prompt_text(instruction: &str) -> String {
    format!(
        "In: What action should the robot take to {}?\nOut:",
        instruction.to_lowercase()
    )
}

/// Tokenizes instructions with a checkpoint's `tokenizer.json`.
pub struct PrismaticPrompt {
    tokenizer: tokenizers::Tokenizer,
    file: PathBuf,
    space_id: i64,
}

impl PrismaticPrompt {
    /// The tokenizer of `file`; it must have a single-character `▁` token.
    pub fn new(tokenizer: tokenizers::Tokenizer, file: &Path) -> Result<Self, LoadError> {
        let space_id = tokenizer
            .token_to_id(SPACE_TOKEN)
            .ok_or_else(|| LoadError::Tokenizer {
                file: file.to_path_buf(),
                detail: format!(
                    "the vocabulary has no single-character \"{SPACE_TOKEN}\" token (Llama-2: 29871), \
                     which the OpenVLA prompt appends"
                ),
            })? as i64;
        Ok(Self {
            tokenizer,
            file: file.to_path_buf(),
            space_id,
        })
    }

    /// The id of `▁`.
    pub fn space_id(&self) -> i64 {
        self.space_id
    }

    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    /// The tokenizer file (for errors).
    pub fn file(&self) -> &Path {
        &self.file
    }

    /// `text`'s ids as the HF tokenizer gives them (`add_special_tokens=True`).
    pub fn encode_text(&self, text: &str) -> Result<Vec<i64>, LoadError> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| LoadError::Tokenizer {
                file: self.file.clone(),
                detail: format!("encoding {text:?}: {e}"),
            })?;
        Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
    }

    /// `[BOS, t1 … tn]` of [`prompt_text`]`(instruction)`.
    pub fn encode_instruction(&self, instruction: &str) -> Result<Vec<i64>, LoadError> {
        self.encode_text(&prompt_text(instruction))
    }
}
