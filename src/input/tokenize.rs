//! Text to token ids, matching OpenAI's CLIP tokenizer.
//!
//! OpenAI cleans text before byte-pair encoding: `ftfy.fix_text`, HTML unescape twice, whitespace
//! collapsed, lower case. The `tokenizers` crate reproduces the BPE from a model's
//! `tokenizer.json`, but not that cleaning, so [`clean`] does it here: the parts of ftfy that
//! change real captions (curly quotes, Latin ligatures, full-width letters, control characters,
//! C1 controls and common UTF-8-read-as-Windows-1252 mojibake), then the HTML and whitespace steps.
//! Sequences are wrapped in start/end tokens and truncated to the context length keeping the end
//! token, as OpenAI's `tokenize(..., truncate=True)` does.

use std::path::Path;

use tokenizers::Tokenizer;
use unicode_normalization::UnicodeNormalization;

use crate::error::StartupError;

/// Token that opens every sequence in CLIP's vocabulary.
pub(crate) const START_TOKEN: &str = "<|startoftext|>";
/// Token that closes every sequence; the text tower pools at its first occurrence.
pub(crate) const END_TOKEN: &str = "<|endoftext|>";

/// A CLIP tokenizer: cleaning, BPE and start/end wrapping.
pub struct ClipTokenizer {
    tokenizer: Tokenizer,
    start: u32,
    end: u32,
    context_length: usize,
}

impl ClipTokenizer {
    /// Loads `tokenizer.json` for sequences of at most `context_length` tokens.
    pub fn from_file(path: &Path, context_length: usize) -> Result<Self, StartupError> {
        if !path.is_file() {
            return Err(StartupError::MissingFile {
                path: path.to_path_buf(),
            });
        }
        let mut tokenizer =
            Tokenizer::from_file(path).map_err(|e| StartupError::malformed(path, e))?;
        tokenizer.with_padding(None);
        tokenizer
            .with_truncation(None)
            .map_err(|e| StartupError::malformed(path, e))?;
        let id = |token: &str| {
            tokenizer
                .token_to_id(token)
                .ok_or_else(|| StartupError::malformed(path, format!("vocabulary has no {token}")))
        };
        let (start, end) = (id(START_TOKEN)?, id(END_TOKEN)?);
        if context_length < 2 {
            return Err(StartupError::malformed(path, "context length below 2"));
        }
        Ok(Self {
            tokenizer,
            start,
            end,
            context_length,
        })
    }

    /// Longest sequence, start and end tokens included.
    pub fn context_length(&self) -> usize {
        self.context_length
    }

    /// Token ids of `text`: start, BPE of the cleaned text (truncated), end. Never longer than the
    /// context length and never padded.
    pub fn encode(&self, text: &str) -> Result<Vec<i64>, String> {
        let cleaned = clean(text);
        let encoding = self
            .tokenizer
            .encode(cleaned.as_str(), false)
            .map_err(|e| format!("cannot tokenize: {e}"))?;
        let body = encoding.get_ids();
        let keep = body.len().min(self.context_length - 2);
        let mut ids = Vec::with_capacity(keep + 2);
        ids.push(i64::from(self.start));
        ids.extend(body[..keep].iter().map(|&i| i64::from(i)));
        ids.push(i64::from(self.end));
        Ok(ids)
    }
}

/// OpenAI's text cleaning: the ftfy fixes that matter for captions, HTML unescaped twice,
/// whitespace collapsed and trimmed, lower case.
pub fn clean(text: &str) -> String {
    // ftfy's `unescape_html="auto"` unescapes first unless the text looks like it holds tags.
    let text = if text.contains('<') {
        text.into()
    } else {
        htmlize::unescape(text)
    };
    let fixed = fix_text(&text);
    let twice = htmlize::unescape(htmlize::unescape(fixed));
    let collapsed = twice.split_whitespace().collect::<Vec<_>>().join(" ");
    collapsed.to_lowercase()
}

/// The subset of `ftfy.fix_text` (default settings) that CLIP captions meet.
fn fix_text(text: &str) -> String {
    let text = fix_mojibake(text);
    // fix_c1_controls: C1 controls left over are Windows-1252 bytes decoded as Latin-1.
    let text: String = text
        .chars()
        .filter_map(|c| match c {
            '\u{0080}'..='\u{009f}' => windows_1252_char(c as u8),
            c => Some(c),
        })
        .collect();
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            // uncurl_quotes
            '\u{2018}'..='\u{201b}' | '\u{02bc}' => out.push('\''),
            '\u{201c}'..='\u{201f}' => out.push('"'),
            // fix_latin_ligatures
            '\u{0132}' => out.push_str("IJ"),
            '\u{0133}' => out.push_str("ij"),
            '\u{0149}' => out.push_str("\u{02bc}n"),
            '\u{01c7}' => out.push_str("LJ"),
            '\u{01c8}' => out.push_str("Lj"),
            '\u{01c9}' => out.push_str("lj"),
            '\u{01ca}' => out.push_str("NJ"),
            '\u{01cb}' => out.push_str("Nj"),
            '\u{01cc}' => out.push_str("nj"),
            '\u{fb00}' => out.push_str("ff"),
            '\u{fb01}' => out.push_str("fi"),
            '\u{fb02}' => out.push_str("fl"),
            '\u{fb03}' => out.push_str("ffi"),
            '\u{fb04}' => out.push_str("ffl"),
            '\u{fb05}' => out.push_str("\u{017f}t"),
            '\u{fb06}' => out.push_str("st"),
            // fix_character_width: full-width ASCII and the ideographic space
            '\u{3000}' | '\u{ff01}'..='\u{ff5e}' => out.extend(c.nfkc()),
            // half-width katakana and hangul become full-width
            '\u{ff61}'..='\u{ffdc}' => out.extend(c.nfkc()),
            // remove_control_chars (tab, newline, form feed and carriage return stay)
            c if is_removed_control(c) => {}
            c => out.push(c),
        }
    }
    out.nfc().collect()
}

/// Characters ftfy's `remove_control_chars` deletes.
fn is_removed_control(c: char) -> bool {
    matches!(c,
        '\u{0000}'..='\u{0008}' | '\u{000b}' | '\u{000e}'..='\u{001f}' | '\u{007f}'
        | '\u{206a}'..='\u{206f}' | '\u{feff}' | '\u{fff9}'..='\u{fffc}'
        | '\u{1d173}'..='\u{1d17a}' | '\u{e0000}'..='\u{e007f}')
}

/// Repairs words that are UTF-8 read as Windows-1252 ("cafÃ©" -> "café").
///
/// A word is re-encoded as Windows-1252 and decoded as UTF-8; it is replaced only when that
/// succeeds and changes it, which text that was never mis-decoded almost never does.
fn fix_mojibake(text: &str) -> std::borrow::Cow<'_, str> {
    if text.is_ascii() {
        return text.into();
    }
    let mut out = String::with_capacity(text.len());
    let mut changed = false;
    for word in text.split_inclusive(char::is_whitespace) {
        match redecode(word) {
            Some(fixed) => {
                out.push_str(&fixed);
                changed = true;
            }
            None => out.push_str(word),
        }
    }
    if changed { out.into() } else { text.into() }
}

fn redecode(word: &str) -> Option<String> {
    if word.is_ascii() {
        return None;
    }
    let bytes = word
        .chars()
        .map(to_windows_1252)
        .collect::<Option<Vec<u8>>>()?;
    let decoded = String::from_utf8(bytes).ok()?;
    (decoded != word).then_some(decoded)
}

/// Windows-1252 bytes 0x80..=0x9f and the characters they stand for.
const WINDOWS_1252_HIGH: [Option<char>; 32] = [
    Some('€'),
    None,
    Some('‚'),
    Some('ƒ'),
    Some('„'),
    Some('…'),
    Some('†'),
    Some('‡'),
    Some('ˆ'),
    Some('‰'),
    Some('Š'),
    Some('‹'),
    Some('Œ'),
    None,
    Some('Ž'),
    None,
    None,
    Some('‘'),
    Some('’'),
    Some('“'),
    Some('”'),
    Some('•'),
    Some('–'),
    Some('—'),
    Some('˜'),
    Some('™'),
    Some('š'),
    Some('›'),
    Some('œ'),
    None,
    Some('ž'),
    Some('Ÿ'),
];

fn windows_1252_char(byte: u8) -> Option<char> {
    WINDOWS_1252_HIGH[usize::from(byte - 0x80)]
}

/// A character's byte in Windows-1252, or in Latin-1 for C1 controls (text mis-decoded either way).
fn to_windows_1252(c: char) -> Option<u8> {
    match c as u32 {
        0..=0xff => Some(c as u8),
        _ => WINDOWS_1252_HIGH
            .iter()
            .position(|&w| w == Some(c))
            .map(|i| 0x80 + i as u8),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleaning_matches_openai_on_tricky_text() {
        assert_eq!(clean("  A   Red\tSnake\n"), "a red snake");
        assert_eq!(clean("the ‘snake’ said “hi”"), "the 'snake' said \"hi\"");
        assert_eq!(clean("ﬁne ﬂowers"), "fine flowers");
        assert_eq!(clean("ＡＢＣ　ｇｒｅｅｎ"), "abc green");
        assert_eq!(
            clean("fish &amp; chips &amp;amp; &lt;b&gt;"),
            "fish & chips & <b>"
        );
        assert_eq!(clean("bell\u{7}char"), "bellchar");
        assert_eq!(clean("caf\u{e9} na\u{ef}ve"), "café naïve");
        assert_eq!(clean("CafÃ© time"), "café time");
        assert_eq!(clean("non\u{a0}breaking"), "non breaking");
    }

    #[test]
    fn windows_1252_round_trips() {
        for b in 0x80u8..=0x9f {
            if let Some(c) = windows_1252_char(b) {
                assert_eq!(to_windows_1252(c), Some(b));
            }
            assert_eq!(to_windows_1252(char::from(b)), Some(b));
        }
        assert_eq!(to_windows_1252('é'), Some(0xe9));
        assert_eq!(to_windows_1252('中'), None);
    }
}
