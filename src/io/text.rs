//! A cursor over a text (or mixed text/binary) file that knows its line and
//! byte position, for error messages.

use super::{MeshReadError, VolumeFormat};

pub(crate) struct Cursor<'a> {
    pub bytes: &'a [u8],
    pub pos: usize,
    /// 1-based line of `pos`.
    pub line: usize,
    pub format: VolumeFormat,
}

impl<'a> Cursor<'a> {
    pub fn new(bytes: &'a [u8], format: VolumeFormat) -> Cursor<'a> {
        Cursor {
            bytes,
            pos: 0,
            line: 1,
            format,
        }
    }

    pub fn at(&self) -> String {
        format!("line {} (byte {})", self.line, self.pos)
    }

    pub fn err(&self, message: impl Into<String>) -> MeshReadError {
        MeshReadError::Syntax {
            format: self.format,
            at: self.at(),
            message: message.into(),
        }
    }

    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    pub fn at_end(&self) -> bool {
        self.pos >= self.bytes.len()
    }

    /// The rest of the current line (without the end of line), moving past it.
    pub fn line_text(&mut self) -> Option<&'a [u8]> {
        if self.at_end() {
            return None;
        }
        let rest = &self.bytes[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        self.pos += (end + 1).min(rest.len());
        self.line += 1;
        let l = &rest[..end];
        Some(l.strip_suffix(b"\r").unwrap_or(l))
    }

    /// The next line that is not blank, trimmed, as text.
    pub fn nonblank_line(&mut self) -> Result<Option<(usize, &'a str)>, MeshReadError> {
        loop {
            let line = self.line;
            let Some(raw) = self.line_text() else {
                return Ok(None);
            };
            let text = std::str::from_utf8(raw).map_err(|_| MeshReadError::Syntax {
                format: self.format,
                at: format!("line {line}"),
                message: "not text (invalid UTF-8)".into(),
            })?;
            let text = text.trim();
            if !text.is_empty() {
                return Ok(Some((line, text)));
            }
        }
    }

    /// The next whitespace-separated token, across lines.
    pub fn token(&mut self) -> Option<&'a [u8]> {
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
            if self.bytes[self.pos] == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
        if self.at_end() {
            return None;
        }
        let start = self.pos;
        while self.pos < self.bytes.len() && !self.bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        Some(&self.bytes[start..self.pos])
    }

    pub fn expect_token(&mut self, what: &str) -> Result<&'a [u8], MeshReadError> {
        self.token()
            .ok_or_else(|| self.err(format!("the file ends where {what} was expected")))
    }

    pub fn parse<T: std::str::FromStr>(&mut self, what: &str) -> Result<T, MeshReadError> {
        let tok = self.expect_token(what)?;
        std::str::from_utf8(tok)
            .ok()
            .and_then(|s| s.parse::<T>().ok())
            .ok_or_else(|| {
                self.err(format!(
                    "{what}: {:?} is not a valid value",
                    String::from_utf8_lossy(&tok[..tok.len().min(40)])
                ))
            })
    }

    /// Skips to just after the end of the current line.
    pub fn skip_line(&mut self) {
        let _ = self.line_text();
    }

    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], MeshReadError> {
        if self.remaining() < n {
            return Err(self.err(format!(
                "{what} needs {n} bytes but only {} are left: the file is truncated",
                self.remaining()
            )));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.line += s.iter().filter(|&&b| b == b'\n').count();
        self.pos += n;
        Ok(s)
    }
}

/// Parses a text token as f64, accepting Fortran-style `D` exponents too.
pub(crate) fn parse_f64(tok: &str) -> Option<f64> {
    tok.parse::<f64>().ok().or_else(|| {
        if tok.contains(['d', 'D']) {
            tok.replace(['d', 'D'], "e").parse().ok()
        } else {
            None
        }
    })
}

/// At most 40 bytes of `s` for an error message, cut at a character boundary.
pub(crate) fn clip(s: &str) -> &str {
    let mut end = s.len().min(40);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}
