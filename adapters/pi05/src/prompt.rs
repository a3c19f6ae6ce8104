//! The π0.5 prompt (`docs/architectures.md`, π0.5):
//!
//! - `cleaned = prompt.strip().replace("_", " ").replace("\n", " ")`;
//! - with discrete state (LeRobot always; openpi when `discrete_state_input`):
//!   `"Task: {cleaned}, State: {d₁ d₂ …};\nAction: "`, `d = digitize(s, linspace(−1,1,257)[:−1]) − 1`
//!   of the quantile-normalized state at its native dimension (−1 … 255), BOS added;
//! - without: `encode(cleaned, BOS) ++ encode("\n")`;
//! - right-padded with id 0 to `max_len` (longer prompts are truncated, as LeRobot's
//!   tokenizer step does), with a validity mask.

use std::path::PathBuf;

use ecovla_nn::LoadError;

use crate::error::Pi05Error;

/// The 256-bin index of one normalized state value: `np.digitize(x, bins) − 1` with
/// `bins = linspace(−1, 1, 257)[:−1]` (exact binary fractions `−1 + j/128`).
pub fn discretize(x: f32) -> i32 {
    let x = x as f64;
    let count = (0..256).filter(|&j| -1.0 + j as f64 / 128.0 <= x).count() as i32;
    count - 1
}

/// Padded token ids and their mask.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTokens {
    /// `max_len` ids, pad 0.
    pub ids: Vec<i64>,
    /// `max_len` flags: `true` for real tokens.
    pub valid: Vec<bool>,
    /// The prompt text as tokenized.
    pub text: String,
}

impl PromptTokens {
    pub fn n_valid(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }
}

/// Builds prompt tokens with the checkpoint's tokenizer.
pub struct PromptBuilder {
    tokenizer: tokenizers::Tokenizer,
    file: PathBuf,
    pub max_len: usize,
    pub discrete_state: bool,
}

impl PromptBuilder {
    pub fn new(
        tokenizer: tokenizers::Tokenizer,
        file: PathBuf,
        max_len: usize,
        discrete_state: bool,
    ) -> Self {
        Self {
            tokenizer,
            file,
            max_len,
            discrete_state,
        }
    }

    fn encode(&self, text: &str, special: bool) -> Result<Vec<i64>, Pi05Error> {
        let enc = self
            .tokenizer
            .encode(text, special)
            .map_err(|e| LoadError::Tokenizer {
                file: self.file.clone(),
                detail: format!("encoding {text:?}: {e}"),
            })?;
        Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
    }

    /// The prompt text for an instruction and a normalized state.
    pub fn text(&self, instruction: &str, normalized_state: &[f32]) -> String {
        let cleaned = instruction.trim().replace(['_', '\n'], " ");
        if self.discrete_state {
            let d: Vec<String> = normalized_state
                .iter()
                .map(|&x| discretize(x).to_string())
                .collect();
            format!("Task: {cleaned}, State: {};\nAction: ", d.join(" "))
        } else {
            cleaned
        }
    }

    /// Tokens of one step.
    pub fn tokens(
        &self,
        instruction: &str,
        normalized_state: &[f32],
    ) -> Result<PromptTokens, Pi05Error> {
        let text = self.text(instruction, normalized_state);
        let mut ids = self.encode(&text, true)?;
        if !self.discrete_state {
            ids.extend(self.encode("\n", false)?);
        }
        ids.truncate(self.max_len);
        let n = ids.len();
        ids.resize(self.max_len, 0);
        let valid = (0..self.max_len).map(|i| i < n).collect();
        Ok(PromptTokens { ids, valid, text })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digitize_matches_numpy() {
        // np.digitize([-1.5, -1.0, -0.99, 0.0, 0.9921875, 1.0, 3.0], linspace(-1,1,257)[:-1]) - 1
        let want = [-1, 0, 1, 128, 255, 255, 255];
        let got: Vec<i32> = [-1.5f32, -1.0, -0.99, 0.0, 0.9921875, 1.0, 3.0]
            .iter()
            .map(|&x| discretize(x))
            .collect();
        assert_eq!(got, want);
        assert_eq!(discretize(0.9921874), 254);
        assert_eq!(discretize(-0.9921875), 1);
    }
}
