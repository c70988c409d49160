//! The resolved study and how it is loaded from a TOML file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::error::{CountOverflow, Diagnostic, StudyError};
use crate::key::Digest;
use crate::law::LawSpec;
use crate::plant::PlantSpec;
use crate::raw::RawStudy;
use crate::reference::Reference;
use crate::settings::{Kernel, OutputSettings, Perturbation, RunSettings};
use crate::source::SourceMap;

/// A validated study: everything the planner needs, with no unresolved choices.
#[derive(Clone, Debug)]
pub struct Study {
    /// `[study] name` (names the default output folder).
    pub name: String,
    /// `[study] description`.
    pub description: Option<String>,
    /// The study file it was read from (for messages; not part of any key).
    pub file: PathBuf,
    /// `[study] seed`.
    pub seed: Option<u64>,
    /// `[study] kernel`.
    pub kernel: Kernel,
    /// Plants in file order.
    pub plants: Vec<PlantSpec>,
    /// References in file order.
    pub references: Vec<Arc<Reference>>,
    /// Laws in file order.
    pub laws: Vec<LawSpec>,
    /// `[run]`.
    pub run: Arc<RunSettings>,
    /// `[perturbation]`.
    pub perturbation: Arc<Perturbation>,
    /// `[output]`.
    pub output: OutputSettings,
    pub(crate) reference_digests: Vec<Digest>,
    pub(crate) run_digest: Digest,
}

impl Study {
    /// Reads and validates a study file; data files are resolved relative to its folder.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, StudyError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| StudyError::Read {
            file: path.to_path_buf(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, path, base)
    }

    /// Validates study text. `file` names it in messages; `base_dir` anchors relative data paths.
    pub fn from_toml(text: &str, file: &Path, base_dir: &Path) -> Result<Self, StudyError> {
        let invalid = |diagnostics: Vec<Diagnostic>| StudyError::Invalid {
            file: file.to_path_buf(),
            diagnostics,
        };
        let doc = match toml::de::DeTable::parse(text) {
            Ok(d) => d,
            Err(e) => {
                let map = SourceMap::text_only(text);
                return Err(invalid(vec![syntax_diagnostic(&e, &map)]));
            }
        };
        let map = SourceMap::build(text, &doc);
        let raw = match RawStudy::deserialize(toml::de::Deserializer::from(doc)) {
            Ok(r) => r,
            Err(e) => return Err(invalid(vec![serde_diagnostic(&e, &map)])),
        };
        crate::validate::validate(raw, file, base_dir).map_err(|mut diags| {
            for d in &mut diags {
                if d.position.is_none() {
                    d.position = d.path.as_ref().and_then(|p| {
                        if d.message.starts_with('`') && d.message.contains("does not belong") {
                            map.locate_key(p)
                        } else {
                            map.locate(p).map(|pos| match d.char_in_value {
                                Some(c) => map.inside_string(pos, c),
                                None => pos,
                            })
                        }
                    });
                }
            }
            diags.sort_by_key(|d| d.position.unwrap_or((usize::MAX, usize::MAX)));
            invalid(diags)
        })
    }

    /// The hash a results folder records for this study (32 hex digits), given the text the
    /// study was read from: of the text alone when the study reads no data, else of the text and
    /// the contents of every data file it reads (CSV/.npy references and Markov parameters), so a
    /// folder does not resume under the same text after a data file was edited (the new data
    /// would give new job keys, and the folder would hold the old and new results side by side).
    pub fn results_hash(&self, text: &str) -> String {
        let data: Vec<Digest> = self
            .references
            .iter()
            .zip(&self.reference_digests)
            .filter(|(r, _)| matches!(r.signal, crate::reference::Signal::Data { .. }))
            .map(|(_, d)| *d)
            .chain(
                self.plants
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| p.kind == crate::plant::PlantKind::Markov)
                    .map(|(i, p)| crate::key::plant_digest(&p.point(i, 0))),
            )
            .collect();
        let mut h = blake3::Hasher::new();
        h.update(text.as_bytes());
        if !data.is_empty() {
            h.update(b"\0ilc-sweep data files\0");
            for d in &data {
                h.update(d);
            }
        }
        h.finalize().to_hex()[..32].to_string()
    }

    /// Number of jobs: plant cases x references x gain points x replicates.
    ///
    /// O(number of axes) when no law has constraints. A law with constraints is counted by
    /// evaluating them on every point of *that law's* gain grid once (the plant, reference
    /// and replicate axes still multiply in O(1)).
    pub fn job_count(&self) -> Result<u64, CountOverflow> {
        let over = |what: &str| CountOverflow {
            what: what.to_owned(),
        };
        let plants = self.plant_cases().ok_or_else(|| over("plant cases"))?;
        let laws = self.law_points().ok_or_else(|| over("gain points"))?;
        plants
            .checked_mul(self.references.len() as u64)
            .and_then(|x| x.checked_mul(laws))
            .and_then(|x| x.checked_mul(u64::from(self.perturbation.replicates)))
            .ok_or_else(|| over("plant cases x references x gain points x replicates"))
    }

    /// Sum over plants of (family points x sampling points).
    pub fn plant_cases(&self) -> Option<u64> {
        self.plants
            .iter()
            .try_fold(0u64, |acc, p| acc.checked_add(p.case_len()?))
    }

    /// Sum over laws of the gain points that pass their constraints.
    pub fn law_points(&self) -> Option<u64> {
        self.laws
            .iter()
            .try_fold(0u64, |acc, l| acc.checked_add(l.count()?))
    }
}

fn syntax_diagnostic(e: &toml::de::Error, map: &SourceMap) -> Diagnostic {
    Diagnostic {
        path: None,
        position: e.span().map(|s| map.line_col(s.start)),
        message: format!("TOML syntax error: {}", e.message().trim()),
        char_in_value: None,
    }
}

/// A serde error from the typed deserialisation: its span gives the position and, through
/// the source map, the field path; the message is rewritten for people.
fn serde_diagnostic(e: &toml::de::Error, map: &SourceMap) -> Diagnostic {
    let span = e.span();
    Diagnostic {
        path: span
            .as_ref()
            .map(|s| map.path_at(s.start))
            .filter(|p| !p.is_root()),
        position: span.map(|s| map.line_col(s.start)),
        message: humanise(e.message()),
        char_in_value: None,
    }
}

/// Rewrites serde's messages: unknown keys and values get the closest known one suggested,
/// type errors say what was expected first, and Rust type names become TOML words.
pub(crate) fn humanise(msg: &str) -> String {
    let msg = msg.trim();
    let ticked =
        |s: &str| -> Vec<String> { s.split('`').skip(1).step_by(2).map(str::to_owned).collect() };
    for (prefix, what) in [("unknown field `", "key"), ("unknown variant `", "value")] {
        if let Some(rest) = msg.strip_prefix(prefix) {
            let (word, tail) = rest.split_once('`').unwrap_or((rest, ""));
            let known = ticked(tail);
            if known.is_empty() {
                return format!("unknown {what} `{word}`: this table takes no keys");
            }
            let hint = crate::suggest::did_you_mean(word, known.iter().map(String::as_str));
            return format!(
                "unknown {what} `{word}`; {hint}expected one of: {}",
                known.join(", ")
            );
        }
    }
    if let Some(rest) = msg.strip_prefix("missing field `") {
        let word = rest.split('`').next().unwrap_or(rest);
        return format!("missing key `{word}`");
    }
    if let Some(rest) = msg.strip_prefix("invalid type: ") {
        if let Some((found, expected)) = rest.split_once(", expected ") {
            return format!(
                "expected {}, found {}",
                rust_words(expected),
                rust_words(found)
            );
        }
    }
    if let Some(rest) = msg.strip_prefix("invalid value: ") {
        if let Some((found, expected)) = rest.split_once(", expected ") {
            return format!(
                "expected {}, found {}",
                rust_words(expected),
                rust_words(found)
            );
        }
    }
    if let Some(rest) = msg.strip_prefix("invalid length ") {
        return format!("wrong number of values: {rest}");
    }
    rust_words(msg)
}

fn rust_words(s: &str) -> String {
    let s = s.trim().trim_end_matches('.');
    let words = [
        ("f64", "a number"),
        ("u64", "a non-negative integer"),
        ("i64", "an integer"),
        ("a sequence", "an array"),
        ("sequence", "an array"),
        ("a boolean", "true or false"),
        ("map", "a table"),
        ("floating point", "float"),
    ];
    if let Some(rest) = s.strip_prefix("struct ") {
        let _ = rest;
        return "a table".to_owned();
    }
    if let Some(rest) = s.strip_prefix("enum ") {
        let _ = rest;
        return "a string".to_owned();
    }
    if s.starts_with("a string") || s.starts_with("string") {
        return s.to_owned();
    }
    for (from, to) in words {
        if s == from {
            return to.to_owned();
        }
    }
    s.replace("`u64`", "a non-negative integer")
        .replace("`f64`", "a number")
}

#[cfg(test)]
mod tests {
    use super::humanise;

    #[test]
    fn humanises_serde_messages() {
        assert_eq!(
            humanise("unknown field `kapa`, expected one of `kappa`, `w0`"),
            "unknown key `kapa`; did you mean `kappa`? expected one of: kappa, w0"
        );
        assert_eq!(
            humanise("unknown variant `fst`, expected one of `fast`, `p-type`"),
            "unknown value `fst`; did you mean `fast`? expected one of: fast, p-type"
        );
        assert_eq!(
            humanise("invalid type: string \"a\", expected f64"),
            "expected a number, found string \"a\""
        );
    }
}
