//! Reading metadata values one key at a time, collecting every problem
//! instead of stopping at the first, so one load reports them all.

use std::collections::BTreeMap;

use crate::core::model::AXES;

pub(super) struct Parser<'a> {
    pub(super) map: &'a BTreeMap<String, String>,
    pub(super) problems: &'a mut Vec<String>,
}

impl<'a> Parser<'a> {
    pub(super) fn problem(&mut self, p: String) {
        self.problems.push(p);
    }

    pub(super) fn optional(&self, key: &str) -> Option<&'a str> {
        self.map.get(key).map(String::as_str)
    }

    pub(super) fn required(&mut self, key: &str) -> Option<&'a str> {
        let v = self.optional(key);
        if v.is_none() {
            self.problem(format!("metadata `{key}` is missing"));
        }
        v
    }

    pub(super) fn parse_with<T>(
        &mut self,
        key: &str,
        expected: &str,
        parse: impl Fn(&str) -> Option<T>,
    ) -> Option<T> {
        let raw = self.required(key)?;
        let v = parse(raw.trim());
        if v.is_none() {
            self.problem(format!("metadata `{key}` is {raw:?}, expected {expected}"));
        }
        v
    }

    pub(super) fn number(
        &mut self,
        key: &str,
        ok: impl Fn(f64) -> bool,
        expected: &str,
    ) -> Option<f64> {
        self.parse_with(key, expected, |s| {
            s.parse::<f64>().ok().filter(|v| v.is_finite() && ok(*v))
        })
    }

    pub(super) fn integer(
        &mut self,
        key: &str,
        ok: impl Fn(u64) -> bool,
        expected: &str,
    ) -> Option<u64> {
        self.parse_with(key, expected, |s| s.parse::<u64>().ok().filter(|v| ok(*v)))
    }

    pub(super) fn optional_parse<T: std::str::FromStr>(&mut self, key: &str) -> Option<T> {
        let raw = self.optional(key)?;
        let v = raw.trim().parse().ok();
        if v.is_none() {
            self.problem(format!("metadata `{key}` is {raw:?}, which does not parse"));
        }
        v
    }

    pub(super) fn list(&mut self, key: &str, len: usize) -> Option<Vec<String>> {
        let raw = self.required(key)?;
        let items: Vec<String> = raw.split(',').map(|s| s.trim().to_string()).collect();
        if items.len() != len || items.iter().any(String::is_empty) {
            self.problem(format!(
                "metadata `{key}` is {raw:?}, expected {len} comma-separated names"
            ));
            return None;
        }
        Some(items)
    }

    pub(super) fn floats(&mut self, key: &str) -> Option<[f64; AXES]> {
        let raw = self.required(key)?;
        let parsed: Option<Vec<f64>> = raw
            .split(',')
            .map(|s| s.trim().parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect();
        match parsed {
            Some(v) if v.len() == AXES => Some(v.try_into().expect("length checked")),
            _ => {
                self.problem(format!(
                    "metadata `{key}` is {raw:?}, expected {AXES} comma-separated finite numbers"
                ));
                None
            }
        }
    }
}
