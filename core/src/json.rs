//! Strict JSON (spec §2.4): one parser for the header and the manifest that applies every rule
//! while parsing — RFC 8259 grammar only, no number that rounds to an infinite binary64, no lone
//! surrogate escape, nesting ≤ [`MAX_JSON_DEPTH`], and no duplicate member names at any level.
//!
//! Values are built as [`serde_json::Value`] so the rest of the crate keeps one JSON model.
//! Integer literals (no fraction, no exponent) that fit `u64` or `i64` become integer numbers
//! (except `-0`, which is −0.0); every other number becomes the nearest `f64`.

use serde_json::{Map, Number, Value};

use crate::limits::MAX_JSON_DEPTH;

/// Parses a complete JSON document (whitespace allowed around it).
pub(crate) fn parse(text: &str) -> Result<Value, String> {
    let mut p = Parser {
        b: text.as_bytes(),
        i: 0,
    };
    p.ws();
    let v = p.value(1)?;
    p.ws();
    if p.i != p.b.len() {
        return Err(p.err("trailing characters after the JSON value"));
    }
    Ok(v)
}

/// Parses a document that must be an object, handing each member to `member` as soon as it is
/// parsed (so a large object is never held as one [`Value`]). Duplicate member names at the top
/// level are the caller's to detect (it sees every name); nested ones are rejected here.
/// `member` errors are returned as `Err(Ok(e))`, JSON errors as `Err(Err(message))`.
pub(crate) fn parse_object_streaming<E>(
    text: &str,
    mut member: impl FnMut(String, Value) -> Result<(), E>,
) -> Result<(), Result<E, String>> {
    let mut p = Parser {
        b: text.as_bytes(),
        i: 0,
    };
    p.ws();
    if p.peek() != Some(b'{') {
        return Err(Err(p.err("not a JSON object")));
    }
    p.i += 1;
    p.ws();
    if p.peek() == Some(b'}') {
        p.i += 1;
    } else {
        loop {
            p.ws();
            let key = p.string().map_err(Err)?;
            p.ws();
            p.expect(b':').map_err(Err)?;
            p.ws();
            let v = p.value(2).map_err(Err)?;
            member(key, v).map_err(Ok)?;
            p.ws();
            match p.next() {
                Some(b',') => continue,
                Some(b'}') => break,
                _ => return Err(Err(p.err("expected `,` or `}` in an object"))),
            }
        }
    }
    p.ws();
    if p.i != p.b.len() {
        return Err(Err(p.err("trailing characters after the JSON value")));
    }
    Ok(())
}

struct Parser<'a> {
    b: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn err(&self, what: &str) -> String {
        format!("{what} at byte {}", self.i)
    }

    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    fn next(&mut self) -> Option<u8> {
        let c = self.peek()?;
        self.i += 1;
        Some(c)
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(self.err(&format!("expected `{}`", c as char)))
        }
    }

    fn ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.i += 1;
        }
    }

    fn literal(&mut self, word: &[u8], v: Value) -> Result<Value, String> {
        if self.b[self.i..].starts_with(word) {
            self.i += word.len();
            Ok(v)
        } else {
            Err(self.err("invalid literal (only true, false and null are JSON)"))
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value, String> {
        match self.peek() {
            Some(b'{') | Some(b'[') if depth > MAX_JSON_DEPTH => {
                Err(self.err(&format!("JSON nested deeper than {MAX_JSON_DEPTH} levels")))
            }
            Some(b'{') => {
                self.i += 1;
                let mut map = Map::new();
                self.ws();
                if self.peek() == Some(b'}') {
                    self.i += 1;
                    return Ok(Value::Object(map));
                }
                loop {
                    self.ws();
                    let at = self.i;
                    let key = self.string()?;
                    self.ws();
                    self.expect(b':')?;
                    self.ws();
                    let v = self.value(depth + 1)?;
                    if map.contains_key(&key) {
                        return Err(format!("duplicate key {key:?} at byte {at}"));
                    }
                    map.insert(key, v);
                    self.ws();
                    match self.next() {
                        Some(b',') => continue,
                        Some(b'}') => return Ok(Value::Object(map)),
                        _ => return Err(self.err("expected `,` or `}` in an object")),
                    }
                }
            }
            Some(b'[') => {
                self.i += 1;
                let mut items = Vec::new();
                self.ws();
                if self.peek() == Some(b']') {
                    self.i += 1;
                    return Ok(Value::Array(items));
                }
                loop {
                    self.ws();
                    items.push(self.value(depth + 1)?);
                    self.ws();
                    match self.next() {
                        Some(b',') => continue,
                        Some(b']') => return Ok(Value::Array(items)),
                        _ => return Err(self.err("expected `,` or `]` in an array")),
                    }
                }
            }
            Some(b'"') => Ok(Value::String(self.string()?)),
            Some(b't') => self.literal(b"true", Value::Bool(true)),
            Some(b'f') => self.literal(b"false", Value::Bool(false)),
            Some(b'n') => self.literal(b"null", Value::Null),
            Some(b'-' | b'0'..=b'9') => self.number(),
            Some(_) => Err(self.err("unexpected character (NaN and Infinity are not JSON)")),
            None => Err(self.err("unexpected end of JSON")),
        }
    }

    fn digits(&mut self) -> usize {
        let start = self.i;
        while matches!(self.peek(), Some(b'0'..=b'9')) {
            self.i += 1;
        }
        self.i - start
    }

    fn number(&mut self) -> Result<Value, String> {
        let start = self.i;
        let negative = self.peek() == Some(b'-');
        if negative {
            self.i += 1;
        }
        let int_start = self.i;
        match self.peek() {
            Some(b'0') => self.i += 1,
            Some(b'1'..=b'9') => {
                self.digits();
            }
            _ => return Err(self.err("invalid number")),
        }
        let int_end = self.i;
        let mut integer = true;
        if self.peek() == Some(b'.') {
            self.i += 1;
            integer = false;
            if self.digits() == 0 {
                return Err(self.err("invalid number: no digit after `.`"));
            }
        }
        if matches!(self.peek(), Some(b'e' | b'E')) {
            self.i += 1;
            integer = false;
            if matches!(self.peek(), Some(b'+' | b'-')) {
                self.i += 1;
            }
            if self.digits() == 0 {
                return Err(self.err("invalid number: no digit in the exponent"));
            }
        }
        // The slice is ASCII, so it is valid UTF-8.
        let text = core::str::from_utf8(&self.b[start..self.i]).unwrap_or("");
        if integer {
            let digits = &self.b[int_start..int_end];
            if !negative {
                if let Ok(v) = text.parse::<u64>() {
                    return Ok(Value::Number(v.into()));
                }
            } else if digits == b"0" {
                // `-0` is not an integer literal (§2.4): it reads as the binary64 −0.0, as
                // the safetensors library and serde_json read it.
            } else if let Ok(v) = text.parse::<i64>() {
                return Ok(Value::Number(v.into()));
            }
        }
        let v: f64 = text
            .parse()
            .map_err(|_| format!("invalid number {text:?} at byte {start}"))?;
        Number::from_f64(v).map(Value::Number).ok_or_else(|| {
            let shown: String = text.chars().take(24).collect();
            format!(
                "number {shown}{} at byte {start} is outside the binary64 range",
                if text.len() > 24 { "..." } else { "" }
            )
        })
    }

    fn hex4(&mut self) -> Result<u32, String> {
        let Some(h) = self.b.get(self.i..self.i + 4) else {
            return Err(self.err("truncated \\u escape"));
        };
        let mut v = 0u32;
        for &c in h {
            let d = (c as char)
                .to_digit(16)
                .ok_or_else(|| self.err("invalid \\u escape"))?;
            v = v * 16 + d;
        }
        self.i += 4;
        Ok(v)
    }

    fn string(&mut self) -> Result<String, String> {
        if self.peek() != Some(b'"') {
            return Err(self.err("expected a string"));
        }
        self.i += 1;
        let mut out = String::new();
        loop {
            let run = self.i;
            while let Some(c) = self.peek() {
                if c == b'"' || c == b'\\' || c < 0x20 {
                    break;
                }
                self.i += 1;
            }
            // Boundaries are at ASCII bytes of a `str`, so the run is valid UTF-8.
            out.push_str(core::str::from_utf8(&self.b[run..self.i]).unwrap_or(""));
            match self.next() {
                Some(b'"') => return Ok(out),
                Some(b'\\') => {
                    let c = match self.next() {
                        Some(b'"') => '"',
                        Some(b'\\') => '\\',
                        Some(b'/') => '/',
                        Some(b'b') => '\u{8}',
                        Some(b'f') => '\u{c}',
                        Some(b'n') => '\n',
                        Some(b'r') => '\r',
                        Some(b't') => '\t',
                        Some(b'u') => {
                            let at = self.i - 2;
                            let hi = self.hex4()?;
                            let code = if (0xD800..0xDC00).contains(&hi) {
                                if self.b[self.i..].starts_with(b"\\u") {
                                    self.i += 2;
                                    let lo = self.hex4()?;
                                    if !(0xDC00..0xE000).contains(&lo) {
                                        return Err(format!(
                                            "lone UTF-16 surrogate escape at byte {at}"
                                        ));
                                    }
                                    0x10000 + ((hi - 0xD800) << 10) + (lo - 0xDC00)
                                } else {
                                    return Err(format!(
                                        "lone UTF-16 surrogate escape at byte {at}"
                                    ));
                                }
                            } else if (0xDC00..0xE000).contains(&hi) {
                                return Err(format!("lone UTF-16 surrogate escape at byte {at}"));
                            } else {
                                hi
                            };
                            char::from_u32(code)
                                .ok_or_else(|| format!("invalid \\u escape at byte {at}"))?
                        }
                        _ => return Err(self.err("invalid escape in a string")),
                    };
                    out.push(c);
                }
                Some(_) => return Err(self.err("control character in a string")),
                None => return Err(self.err("unterminated string")),
            }
        }
    }
}

/// "a number (1.5)": the JSON kind and a short rendering of `v`, for error messages.
pub(crate) fn describe(v: &Value) -> String {
    let s = match v {
        Value::Null => "null",
        Value::Bool(_) => "a bool",
        // serde_json prints −0.0 as "-0.0" whatever the file spelled; say what it is (§2.4).
        Value::Number(n) if n.as_f64().is_some_and(|x| x == 0.0 && x.is_sign_negative()) => {
            return "negative zero (-0, a number, not an integer literal: §2.4)".to_string();
        }
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    };
    let mut text = v.to_string();
    if text.len() > 60 {
        let mut cut = 57;
        while !text.is_char_boundary(cut) {
            cut -= 1;
        }
        text.truncate(cut);
        text.push_str("...");
    }
    format!("{s} ({text})")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules() {
        assert!(parse("{\"a\":1,\"a\":2}").is_err());
        assert!(parse("{\"a\":1,\"\\u0061\":2}").is_err());
        assert!(parse("{\"x\":{\"a\":1,\"a\":2}}").is_err());
        assert!(parse("[\"\\ud800\"]").is_err());
        assert!(parse("[\"\\udc00\"]").is_err());
        assert!(parse("[\"\\ud800\\u0041\"]").is_err());
        assert_eq!(
            parse("\"\\ud83e\\udd16\"").unwrap(),
            Value::String("\u{1F916}".into())
        );
        assert!(parse("1e400").is_err());
        assert!(parse(&"9".repeat(310)).is_err());
        assert_eq!(parse("1e-400").unwrap().as_f64(), Some(0.0));
        assert!(parse("-0").unwrap().as_u64().is_none());
        assert!(
            parse("-0")
                .unwrap()
                .as_f64()
                .is_some_and(|x| x == 0.0 && x.is_sign_negative())
        );
        assert!(parse("-0.0").unwrap().as_u64().is_none());
        // Messages say what the file holds, not serde_json's "-0.0" (issue 10 item 2).
        let shown = describe(&parse("-0").unwrap());
        assert!(shown.starts_with("negative zero (-0"), "{shown}");
        assert_eq!(describe(&parse("1.5").unwrap()), "a number (1.5)");
        assert_eq!(
            parse("18446744073709551615").unwrap().as_u64(),
            Some(u64::MAX)
        );
        assert!(parse("18446744073709551616").unwrap().as_u64().is_none());
        assert_eq!(
            parse("-9223372036854775808").unwrap().as_i64(),
            Some(i64::MIN)
        );
        for bad in [
            "NaN",
            "Infinity",
            "01",
            "1.",
            ".5",
            "+1",
            "[1,]",
            "{\"a\":1,}",
            "tru",
            "\"\t\"",
            "",
            "[] x",
            "'a'",
        ] {
            assert!(parse(bad).is_err(), "{bad}");
        }
        let deep64 = "[".repeat(64) + &"]".repeat(64);
        assert!(parse(&deep64).is_ok());
        let deep65 = "[".repeat(65) + &"]".repeat(65);
        assert!(parse(&deep65).is_err());
        assert!(parse(" \t\n\r{} \r\n\t").is_ok());
    }
}
