//! UMT5's tokenizer as Wan and Fast-WAM call it (`wan/modules/tokenizers.py`,
//! `HuggingfaceTokenizer(name, seq_len=text_len, clean='whitespace')`): the text cleaned, encoded
//! by the `tokenizers` crate from the directory's `tokenizer.json` with the post-processor's `</s>`,
//! cut to `text_len` tokens with `</s>` kept last. The padding (`<pad>` = 0 to `text_len`, mask 0)
//! is never computed (`models::umt5`), so a prompt's tokens are its real ones.
//!
//! Cleaning: upstream runs `ftfy.fix_text` where ftfy is installed, then `html.unescape` twice,
//! strips, and turns every run of whitespace into one space. Here: the parts of ftfy's defaults
//! that change well-formed text (NFC, curly quotes straightened, the Latin ligatures and the
//! full-width ASCII forms replaced by their letters), then the HTML unescaping twice
//! (`htmlize`, HTML5's entities), the strip and the whitespace runs. ftfy's repair of mojibake
//! (text decoded with the wrong codec) is not done: a prompt typed as text has none.

use std::path::{Path, PathBuf};
use tokenizers::Tokenizer;
use unicode_normalization::UnicodeNormalization;

/// Opening a tokenizer or tokenizing a prompt failed.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    /// The directory holds `spiece.model` but no `tokenizer.json`.
    #[error("{dir}: no tokenizer.json beside spiece.model; the Rust tokenizer reads tokenizer.json. Use the google/umt5-xxl/ directory of Wan-AI/Wan2.1-T2V-1.3B (it has one), or write it once with transformers: `AutoTokenizer.from_pretrained(\"{dir}\").save_pretrained(\"{dir}\")`")]
    OnlySentencePiece { dir: PathBuf },
    /// The file cannot be read or is not a tokenizer.
    #[error("{path}: not a tokenizer.json: {detail}")]
    File { path: PathBuf, detail: String },
    /// The tokenizer has no `</s>` token.
    #[error("{path}: the tokenizer has no </s> token (a T5/UMT5 tokenizer has it as id 1)")]
    NoEos { path: PathBuf },
    /// Nothing is left of the text once cleaned.
    #[error("the text is empty once its whitespace is cleaned")]
    Empty,
    /// The tokenizer failed on the text.
    #[error("tokenizing failed: {0}")]
    Encode(String),
}

/// A prompt's tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    /// The real tokens, `</s>` last: at most `text_len`.
    pub ids: Vec<u32>,
    /// How many tokens the whole text had (`</s>` included): more than `ids.len()` when cut.
    pub total: usize,
}

impl Tokens {
    /// Whether the text was longer than `text_len` tokens and was cut.
    pub fn truncated(&self) -> bool {
        self.total > self.ids.len()
    }

    /// The ids padded with `<pad>` (0) to `text_len`, as upstream feeds the encoder, and the mask.
    pub fn padded(&self, text_len: usize) -> (Vec<u32>, Vec<u8>) {
        let mut ids = self.ids.clone();
        let mut mask = vec![1u8; ids.len()];
        ids.resize(text_len.max(ids.len()), 0);
        mask.resize(ids.len(), 0);
        (ids, mask)
    }
}

/// UMT5's tokenizer at a prompt length.
pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    text_len: usize,
    eos: u32,
    path: PathBuf,
}

impl PromptTokenizer {
    /// Opens `path`: a `tokenizer.json`, or a directory holding one (`google/umt5-xxl/`).
    pub fn open(path: &Path, text_len: usize) -> Result<Self, TokenizerError> {
        let file = if path.is_dir() {
            let json = path.join("tokenizer.json");
            if !json.is_file() && path.join("spiece.model").is_file() {
                return Err(TokenizerError::OnlySentencePiece {
                    dir: path.to_path_buf(),
                });
            }
            json
        } else {
            path.to_path_buf()
        };
        let tokenizer = Tokenizer::from_file(&file).map_err(|e| TokenizerError::File {
            path: file.clone(),
            detail: e.to_string(),
        })?;
        let eos = tokenizer
            .token_to_id("</s>")
            .ok_or_else(|| TokenizerError::NoEos { path: file.clone() })?;
        Ok(Self {
            tokenizer,
            text_len: text_len.max(1),
            eos,
            path: file,
        })
    }

    /// The tokenizer file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Tokens per prompt.
    pub fn text_len(&self) -> usize {
        self.text_len
    }

    /// The largest id it emits plus one (an encoder's embedding must have at least these rows).
    pub fn ids(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    /// `text` cleaned and tokenized, `</s>` last, cut to `text_len` tokens as transformers'
    /// truncation does (the first `text_len − 1`, then `</s>`).
    pub fn encode(&self, text: &str) -> Result<Tokens, TokenizerError> {
        let text = clean(text);
        if text.is_empty() {
            return Err(TokenizerError::Empty);
        }
        let encoding = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| TokenizerError::Encode(e.to_string()))?;
        let mut ids = encoding.get_ids().to_vec();
        let total = ids.len();
        if total > self.text_len {
            ids.truncate(self.text_len - 1);
            ids.push(self.eos);
        }
        Ok(Tokens { ids, total })
    }
}

/// Upstream's `whitespace_clean(basic_clean(text))`, with ftfy's defaults for well-formed text
/// (see the module's docs).
pub fn clean(text: &str) -> String {
    let mut fixed = String::with_capacity(text.len());
    for c in text.nfc().map(uncurl) {
        // The Latin ligatures (U+FB00..U+FB06) and the full-width ASCII forms (U+FF01..U+FF5E,
        // U+3000) as ftfy's fix_latin_ligatures and fix_character_width give them.
        if matches!(c, '\u{FB00}'..='\u{FB06}' | '\u{FF01}'..='\u{FF5E}' | '\u{3000}') {
            fixed.extend(std::iter::once(c).nfkc());
        } else {
            fixed.push(c);
        }
    }
    let once = htmlize::unescape(fixed.as_str()).into_owned();
    let twice = htmlize::unescape(once.as_str()).into_owned();
    twice.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// ftfy's `uncurl_quotes`: the curly single and double quotes as `'` and `"`.
fn uncurl(c: char) -> char {
    match c {
        '\u{2018}' | '\u{2019}' | '\u{201A}' | '\u{201B}' => '\'',
        '\u{201C}' | '\u{201D}' | '\u{201E}' | '\u{201F}' => '"',
        c => c,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/text")
    }

    /// The ids of Hugging Face's own tokenizers (Python `tokenizers` 0.21.4,
    /// `Tokenizer.from_file(tokenizer.json).encode(text).ids`) for these prompts; SentencePiece
    /// on the fixture's `spiece.model` (plus `</s>`) gives the same for all but the literal
    /// `</s>`, which the added tokens match in the raw text.
    const EXPECTED: [(&str, &[u32]); 6] = [
        (
            "A video recorded from a robot's point of view executing the following instruction: put the black bowl on the plate",
            &[16, 18, 20, 11, 10, 14, 15, 13, 9, 19, 6, 17, 21, 4, 22, 8, 29, 26, 12, 23, 7, 30, 4, 100, 130, 24, 4, 37, 1],
        ),
        (
            "pick up the 3 red cubes, then stack them!",
            &[31, 32, 4, 25, 412, 105, 257, 96, 499, 47, 9, 35, 4, 119, 279, 324, 4, 275, 3, 1],
        ),
        (
            "Mets le bol noir sur l'assiette.",
            &[25, 491, 47, 12, 9, 61, 25, 499, 217, 362, 25, 119, 217, 395, 73, 96, 50, 253, 13, 89, 9, 9, 56, 47, 12, 12, 47, 27, 1],
        ),
        (
            "把黑色的碗放在盘子上",
            &[25, 401, 3, 464, 469, 466, 438, 436, 467, 437, 430, 1],
        ),
        ("open the drawer </s> now", &[45, 4, 38, 25, 1, 25, 119, 217, 498, 1]),
        (
            "Größe: 12.5 cm — ok?",
            &[25, 490, 50, 483, 413, 47, 7, 25, 98, 283, 27, 202, 257, 275, 25, 3, 25, 217, 135, 3, 1],
        ),
    ];

    #[test]
    fn ids_match_hugging_faces_tokenizer_on_the_fixture() {
        let t = PromptTokenizer::open(&fixture(), 128).expect("open the fixture's directory");
        for (text, ids) in EXPECTED {
            let got = t.encode(text).expect("encode");
            assert_eq!(got.ids, ids, "{text:?}");
            assert!(!got.truncated());
        }
        assert_eq!(t.ids(), 504, "500 pieces and 4 sentinels");
    }

    #[test]
    fn a_long_text_is_cut_with_the_end_token_kept_last() {
        let t = PromptTokenizer::open(&fixture().join("tokenizer.json"), 8).expect("open");
        let got = t.encode(EXPECTED[0].0).expect("encode");
        assert_eq!(got.ids, [16, 18, 20, 11, 10, 14, 15, 1]);
        assert_eq!(got.total, 29);
        assert!(got.truncated());
        let (ids, mask) = t.encode("open").expect("encode").padded(8);
        assert_eq!(ids.len(), 8);
        assert_eq!(mask, [1, 1, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&ids[2..], [0; 6]);
    }

    #[test]
    fn text_is_cleaned_as_upstream_does() {
        assert_eq!(clean("  put\tthe\n\n bowl  "), "put the bowl");
        // html.unescape twice: "&amp;amp;" is "&".
        assert_eq!(clean("salt &amp;amp; pepper &lt;3"), "salt & pepper <3");
        assert_eq!(
            clean("the robot\u{2019}s \u{201C}cup\u{201D}"),
            "the robot's \"cup\""
        );
        assert_eq!(
            clean("\u{FB01}ll the \u{FF23}\u{FF35}\u{FF30}"),
            "fill the CUP"
        );
        // NFC: e + combining acute is é.
        assert_eq!(clean("cafe\u{301}"), "caf\u{e9}");
        let t = PromptTokenizer::open(&fixture(), 128).expect("open");
        assert_eq!(
            t.encode("  pick up the 3  red cubes,\tthen stack them!  ")
                .expect("encode"),
            t.encode(EXPECTED[1].0).expect("encode")
        );
    }

    #[test]
    fn bad_input_is_a_clear_error() {
        let t = PromptTokenizer::open(&fixture(), 128).expect("open");
        assert!(matches!(t.encode(" \t\n"), Err(TokenizerError::Empty)));
        // A 10 000-character task is cut, not refused.
        let long = "put the bowl ".repeat(800);
        let got = t.encode(&long).expect("a long task is cut");
        assert_eq!(got.ids.len(), 128);
        assert_eq!(got.ids.last(), Some(&1));
        let dir = std::env::temp_dir().join(format!("wam-spiece-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(fixture().join("spiece.model"), dir.join("spiece.model")).unwrap();
        let e = PromptTokenizer::open(&dir, 128)
            .err()
            .expect("no tokenizer.json");
        assert!(e.to_string().contains("save_pretrained"), "{e}");
        std::fs::write(dir.join("tokenizer.json"), b"{ not json").unwrap();
        let e = PromptTokenizer::open(&dir, 128)
            .err()
            .expect("a broken file");
        assert!(e.to_string().contains("not a tokenizer.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
