//! Positions in the study file: an owned tree of toml spans, used to turn a field path into
//! `line:col` and a parser error's span back into a field path.

use std::ops::Range;

use toml::de::{DeTable, DeValue};
use toml::Spanned;

use crate::path::{FieldPath, Segment};

#[derive(Debug, Clone)]
enum Node {
    Table(Vec<Entry>),
    Array(Vec<(Range<usize>, Node)>),
    Leaf,
}

#[derive(Debug, Clone)]
struct Entry {
    key: String,
    key_span: Range<usize>,
    value_span: Range<usize>,
    node: Node,
}

/// The text of a study file with the span of every key and value it holds.
#[derive(Debug, Clone)]
pub struct SourceMap {
    text: String,
    line_starts: Vec<usize>,
    root: Node,
}

impl SourceMap {
    /// A map with positions but no structure (used when the file did not parse).
    pub(crate) fn text_only(text: &str) -> Self {
        Self {
            text: text.to_owned(),
            line_starts: line_starts(text),
            root: Node::Leaf,
        }
    }

    /// Builds the span tree of a parsed document.
    pub(crate) fn build(text: &str, doc: &Spanned<DeTable<'_>>) -> Self {
        Self {
            text: text.to_owned(),
            line_starts: line_starts(text),
            root: table_node(doc.get_ref()),
        }
    }

    /// 1-based line and column (in characters) of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let offset = offset.min(self.text.len());
        let line = match self.line_starts.binary_search(&offset) {
            Ok(i) => i,
            Err(i) => i.saturating_sub(1),
        };
        let start = self.line_starts[line];
        let mut end = offset;
        while end > start && !self.text.is_char_boundary(end) {
            end -= 1;
        }
        let col = self.text[start..end].chars().count();
        (line + 1, col + 1)
    }

    /// The position of the `c`-th (1-based) character inside the basic or literal string that
    /// starts at `pos`, when the string is on one line and has no escapes before it; else `pos`.
    pub fn inside_string(&self, pos: (usize, usize), c: usize) -> (usize, usize) {
        let Some(&start) = self.line_starts.get(pos.0.wrapping_sub(1)) else {
            return pos;
        };
        let line = self.text[start..].lines().next().unwrap_or("");
        let chars: Vec<char> = line.chars().collect();
        let open = pos.1.wrapping_sub(1);
        match chars.get(open) {
            Some('"') | Some('\'') => {
                let body = &chars[open + 1..];
                let before: &[char] = &body[..c.saturating_sub(1).min(body.len())];
                let closed = body.iter().position(|ch| *ch == chars[open]);
                if before.contains(&'\\') || closed.is_some_and(|e| e + 1 < c) {
                    pos
                } else {
                    (pos.0, pos.1 + c)
                }
            }
            _ => pos,
        }
    }

    /// The position of the value at `path`; when the path does not exist (a missing key),
    /// the position of its deepest existing ancestor. `None` for the root.
    pub fn locate(&self, path: &FieldPath) -> Option<(usize, usize)> {
        let mut node = &self.root;
        let mut best: Option<usize> = None;
        for seg in &path.0 {
            match (seg, node) {
                (Segment::Key(k), Node::Table(entries)) => {
                    match entries.iter().find(|e| &e.key == k) {
                        Some(e) => {
                            best = Some(e.value_span.start);
                            node = &e.node;
                        }
                        None => break,
                    }
                }
                (Segment::Index(i), Node::Array(items)) => match items.get(*i) {
                    Some((span, n)) => {
                        best = Some(span.start);
                        node = n;
                    }
                    None => break,
                },
                _ => break,
            }
        }
        best.map(|o| self.line_col(o))
    }

    /// The position of the key (not the value) at `path`, for unknown-key messages.
    pub fn locate_key(&self, path: &FieldPath) -> Option<(usize, usize)> {
        let (last, parent) = path.0.split_last()?;
        let Segment::Key(k) = last else {
            return self.locate(path);
        };
        let mut node = &self.root;
        for seg in parent {
            node = match (seg, node) {
                (Segment::Key(k), Node::Table(entries)) => {
                    &entries.iter().find(|e| &e.key == k)?.node
                }
                (Segment::Index(i), Node::Array(items)) => &items.get(*i)?.1,
                _ => return self.locate(path),
            };
        }
        match node {
            Node::Table(entries) => entries
                .iter()
                .find(|e| &e.key == k)
                .map(|e| self.line_col(e.key_span.start)),
            _ => self.locate(path),
        }
    }

    /// The deepest field path whose own key or value span contains `offset` (searched over
    /// the whole tree: a table opened by a `[header]` does not span its body).
    pub fn path_at(&self, offset: usize) -> FieldPath {
        fn walk(
            node: &Node,
            offset: usize,
            path: &mut Vec<Segment>,
            best: &mut Option<Vec<Segment>>,
        ) {
            match node {
                Node::Table(entries) => {
                    for e in entries {
                        path.push(Segment::Key(e.key.clone()));
                        if (contains(&e.key_span, offset) || contains(&e.value_span, offset))
                            && best.as_ref().is_none_or(|b| path.len() >= b.len())
                        {
                            *best = Some(path.clone());
                        }
                        walk(&e.node, offset, path, best);
                        path.pop();
                    }
                }
                Node::Array(items) => {
                    for (i, (span, n)) in items.iter().enumerate() {
                        path.push(Segment::Index(i));
                        if contains(span, offset)
                            && best.as_ref().is_none_or(|b| path.len() >= b.len())
                        {
                            *best = Some(path.clone());
                        }
                        walk(n, offset, path, best);
                        path.pop();
                    }
                }
                Node::Leaf => {}
            }
        }
        let mut best = None;
        walk(&self.root, offset, &mut Vec::new(), &mut best);
        FieldPath(best.unwrap_or_default())
    }
}

fn contains(span: &Range<usize>, offset: usize) -> bool {
    span.start <= offset && (offset < span.end || (span.is_empty() && offset == span.start))
}

fn line_starts(text: &str) -> Vec<usize> {
    std::iter::once(0)
        .chain(text.match_indices('\n').map(|(i, _)| i + 1))
        .collect()
}

fn table_node(table: &DeTable<'_>) -> Node {
    Node::Table(
        table
            .iter()
            .map(|(k, v)| Entry {
                key: k.get_ref().to_string(),
                key_span: k.span(),
                value_span: v.span(),
                node: value_node(v.get_ref()),
            })
            .collect(),
    )
}

fn value_node(value: &DeValue<'_>) -> Node {
    match value {
        DeValue::Table(t) => table_node(t),
        DeValue::Array(a) => Node::Array(
            a.iter()
                .map(|v| (v.span(), value_node(v.get_ref())))
                .collect(),
        ),
        _ => Node::Leaf,
    }
}
