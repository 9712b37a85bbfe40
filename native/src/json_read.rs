//! A JSON reader that accepts and refuses what the Python kernel's reader (orjson) does, and
//! tells a refused number apart the way `_invalid_json_reason` does.
//!
//! orjson (yyjson underneath) refuses: invalid UTF-8 anywhere (checked before parsing), a byte
//! order mark, NaN and Infinity literals, numbers beyond the double range, nesting deeper than
//! 1024 containers, lone surrogates in `\u` escapes, raw control characters in strings,
//! trailing commas and content after the document. Integers that fit u64 (or i64 when
//! negative) stay integers, others become doubles; `-0` is the integer 0; a duplicate key's
//! last value wins. The reader stops at the first error, as yyjson does, so that the reason
//! (`non_finite` or `not_json`) is the one of the first faulty spot.

use std::borrow::Cow;

/// Deepest nesting of arrays and objects orjson accepts.
const MAX_DEPTH: usize = 1024;

/// Why a payload is not a JSON document the service reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsonError {
    /// A NaN or Infinity literal where a value was expected, or a number beyond ±f64::MAX.
    NonFinite,
    /// Anything else.
    NotJson,
}

/// A parsed JSON value; strings borrow from the payload unless they hold escapes.
#[derive(Debug)]
pub enum Value<'a> {
    Null,
    Bool,
    /// An integer literal within u64.
    Unsigned(u64),
    /// A negative integer literal within i64 (or `-0`).
    Signed(i64),
    Float(f64),
    Str,
    Array(Vec<Value<'a>>),
    Object(Vec<(Cow<'a, str>, Value<'a>)>),
}

impl<'a> Value<'a> {
    /// The value of `key` (the last one when the key is repeated), None when absent or null:
    /// what Python's `dict.get` gives for a JSON object.
    pub fn get(&self, key: &str) -> Option<&Value<'a>> {
        match self {
            Value::Object(members) => members
                .iter()
                .rev()
                .find(|(k, _)| k == key)
                .map(|(_, v)| v)
                .filter(|v| !matches!(v, Value::Null)),
            _ => None,
        }
    }

    /// The value as a float when it is a JSON number (Python's `float(int)` for integers:
    /// round to nearest, ties to even).
    pub fn number(&self) -> Option<f64> {
        match *self {
            Value::Float(v) => Some(v),
            Value::Unsigned(v) => Some(v as f64),
            Value::Signed(v) => Some(v as f64),
            _ => None,
        }
    }
}

/// Parses one JSON document.
pub fn parse(payload: &[u8]) -> Result<Value<'_>, JsonError> {
    let text = std::str::from_utf8(payload).map_err(|_| JsonError::NotJson)?;
    let mut reader = Reader {
        text,
        bytes: payload,
        pos: 0,
    };
    reader.skip_ws();
    if reader.pos == payload.len() {
        return Err(JsonError::NotJson);
    }
    let value = reader.value(0)?;
    reader.skip_ws();
    if reader.pos != payload.len() {
        return Err(JsonError::NotJson);
    }
    Ok(value)
}

struct Reader<'a> {
    text: &'a str,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn peek(&self) -> Option<u8> {
        self.bytes.get(self.pos).copied()
    }

    fn skip_ws(&mut self) {
        while let Some(b' ' | b'\t' | b'\n' | b'\r') = self.peek() {
            self.pos += 1;
        }
    }

    /// `non_finite` when the bytes at `at` spell NaN or Inf, else `not_json`: the reason the
    /// Python reader gives for an unexpected character where a value was expected.
    fn unexpected(&self, at: usize) -> JsonError {
        match self.bytes.get(at..at + 3) {
            Some(b"NaN") | Some(b"Inf") => JsonError::NonFinite,
            _ => JsonError::NotJson,
        }
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, JsonError> {
        match self.peek() {
            Some(b'{') => self.object(depth + 1),
            Some(b'[') => self.array(depth + 1),
            Some(b'"') => self.string().map(|_| Value::Str),
            Some(b'-' | b'0'..=b'9') => self.number(),
            Some(b't') => self.literal(b"true", Value::Bool),
            Some(b'f') => self.literal(b"false", Value::Bool),
            Some(b'n') => self.literal(b"null", Value::Null),
            _ => Err(self.unexpected(self.pos)),
        }
    }

    fn literal(&mut self, word: &[u8], value: Value<'a>) -> Result<Value<'a>, JsonError> {
        if self.bytes[self.pos..].starts_with(word) {
            self.pos += word.len();
            Ok(value)
        } else {
            Err(JsonError::NotJson)
        }
    }

    fn object(&mut self, depth: usize) -> Result<Value<'a>, JsonError> {
        if depth > MAX_DEPTH {
            return Err(JsonError::NotJson);
        }
        self.pos += 1;
        let mut members = Vec::with_capacity(4);
        self.skip_ws();
        if self.peek() == Some(b'}') {
            self.pos += 1;
            return Ok(Value::Object(members));
        }
        loop {
            if self.peek() != Some(b'"') {
                return Err(JsonError::NotJson); // a key was expected: never non_finite
            }
            let key = self.string()?;
            self.skip_ws();
            if self.peek() != Some(b':') {
                return Err(JsonError::NotJson);
            }
            self.pos += 1;
            self.skip_ws();
            let value = self.value(depth)?;
            members.push((key, value));
            self.skip_ws();
            match self.peek() {
                Some(b',') => {
                    self.pos += 1;
                    self.skip_ws();
                }
                Some(b'}') => {
                    self.pos += 1;
                    return Ok(Value::Object(members));
                }
                _ => return Err(JsonError::NotJson),
            }
        }
    }

    fn array(&mut self, depth: usize) -> Result<Value<'a>, JsonError> {
        if depth > MAX_DEPTH {
            return Err(JsonError::NotJson);
        }
        self.pos += 1;
        let mut items = Vec::with_capacity(3);
        self.skip_ws();
        if self.peek() == Some(b']') {
            self.pos += 1;
            return Ok(Value::Array(items));
        }
        loop {
            self.skip_ws();
            items.push(self.value(depth)?);
            self.skip_ws();
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b']') => {
                    self.pos += 1;
                    return Ok(Value::Array(items));
                }
                _ => return Err(JsonError::NotJson),
            }
        }
    }

    fn hex4(&self, at: usize) -> Result<u32, JsonError> {
        let digits = self.bytes.get(at..at + 4).ok_or(JsonError::NotJson)?;
        let mut code = 0u32;
        for &d in digits {
            let nibble = (d as char).to_digit(16).ok_or(JsonError::NotJson)?;
            code = code * 16 + nibble;
        }
        Ok(code)
    }

    /// A string at `pos` (on its opening quote), decoded.
    fn string(&mut self) -> Result<Cow<'a, str>, JsonError> {
        let start = self.pos + 1;
        let mut i = start;
        // The common case: no escape, borrowed.
        loop {
            match self.bytes.get(i) {
                None => return Err(JsonError::NotJson),
                Some(b'"') => {
                    self.pos = i + 1;
                    return Ok(Cow::Borrowed(&self.text[start..i]));
                }
                Some(b'\\') => break,
                Some(&b) if b < 0x20 => return Err(JsonError::NotJson),
                Some(_) => i += 1,
            }
        }
        let mut out = String::from(&self.text[start..i]);
        loop {
            match self.bytes.get(i) {
                None => return Err(JsonError::NotJson),
                Some(b'"') => {
                    self.pos = i + 1;
                    return Ok(Cow::Owned(out));
                }
                Some(b'\\') => {
                    let escaped = *self.bytes.get(i + 1).ok_or(JsonError::NotJson)?;
                    i += 2;
                    let simple = match escaped {
                        b'"' => Some('"'),
                        b'\\' => Some('\\'),
                        b'/' => Some('/'),
                        b'b' => Some('\u{8}'),
                        b'f' => Some('\u{c}'),
                        b'n' => Some('\n'),
                        b'r' => Some('\r'),
                        b't' => Some('\t'),
                        b'u' => None,
                        _ => return Err(JsonError::NotJson),
                    };
                    if let Some(c) = simple {
                        out.push(c);
                        continue;
                    }
                    let high = self.hex4(i)?;
                    i += 4;
                    let code = match high {
                        0xD800..=0xDBFF => {
                            if self.bytes.get(i..i + 2) != Some(b"\\u") {
                                return Err(JsonError::NotJson);
                            }
                            let low = self.hex4(i + 2)?;
                            if !(0xDC00..=0xDFFF).contains(&low) {
                                return Err(JsonError::NotJson);
                            }
                            i += 6;
                            0x10000 + ((high - 0xD800) << 10) + (low - 0xDC00)
                        }
                        0xDC00..=0xDFFF => return Err(JsonError::NotJson),
                        _ => high,
                    };
                    out.push(char::from_u32(code).ok_or(JsonError::NotJson)?);
                }
                Some(&b) if b < 0x20 => return Err(JsonError::NotJson),
                Some(_) => {
                    // Copy one UTF-8 character (the payload was checked to be UTF-8).
                    let c = self.text[i..].chars().next().ok_or(JsonError::NotJson)?;
                    out.push(c);
                    i += c.len_utf8();
                }
            }
        }
    }

    fn digits(&mut self) -> usize {
        let start = self.pos;
        while let Some(b'0'..=b'9') = self.peek() {
            self.pos += 1;
        }
        self.pos - start
    }

    fn number(&mut self) -> Result<Value<'a>, JsonError> {
        let start = self.pos;
        let negative = self.peek() == Some(b'-');
        if negative {
            self.pos += 1;
            if !matches!(self.peek(), Some(b'0'..=b'9')) {
                return Err(self.unexpected(self.pos));
            }
        }
        let int_start = self.pos;
        let int_digits = self.digits();
        if int_digits > 1 && self.bytes[int_start] == b'0' {
            return Err(JsonError::NotJson); // leading zero
        }
        let mut integer = true;
        if self.peek() == Some(b'.') {
            self.pos += 1;
            if self.digits() == 0 {
                return Err(JsonError::NotJson);
            }
            integer = false;
        }
        if let Some(b'e' | b'E') = self.peek() {
            self.pos += 1;
            if let Some(b'+' | b'-') = self.peek() {
                self.pos += 1;
            }
            if self.digits() == 0 {
                return Err(JsonError::NotJson);
            }
            integer = false;
        }
        let literal = &self.text[start..self.pos];
        if integer {
            if negative {
                if let Ok(v) = literal.parse::<i64>() {
                    return Ok(Value::Signed(v));
                }
            } else if let Ok(v) = literal.parse::<u64>() {
                return Ok(Value::Unsigned(v));
            }
        }
        let v: f64 = literal.parse().map_err(|_| JsonError::NotJson)?;
        if v.is_finite() {
            Ok(Value::Float(v))
        } else {
            Err(JsonError::NonFinite)
        }
    }
}
