//! Constraints on gain points: small boolean expressions such as `lp2 <= lp1` or
//! `abs(k2) < 0.5 and ld1 + ld2 < 1`, parsed once and evaluated per point.
//!
//! Grammar (lowest precedence first): `or`/`||`, `and`/`&&`, `not`/`!`, one comparison
//! (`< <= > >= == !=`), `+ -`, `* /`, unary `-`, `^` (right-associative), atoms: numbers,
//! variables, `abs min max sqrt exp ln` calls, parentheses.

use std::fmt;

/// A parsed constraint expression.
#[derive(Clone, Debug, PartialEq)]
pub struct Constraint {
    /// The text as written.
    pub text: String,
    expr: Bool,
}

#[derive(Clone, Debug, PartialEq)]
enum Num {
    Const(f64),
    Var(usize),
    Neg(Box<Num>),
    Bin(char, Box<Num>, Box<Num>),
    Call(Func, Vec<Num>),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Func {
    Abs,
    Min,
    Max,
    Sqrt,
    Exp,
    Ln,
}

#[derive(Clone, Debug, PartialEq)]
enum Bool {
    Cmp(Cmp, Num, Num),
    And(Box<Bool>, Box<Bool>),
    Or(Box<Bool>, Box<Bool>),
    Not(Box<Bool>),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Cmp {
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
    Ne,
}

/// Why a constraint does not parse.
#[derive(Clone, Debug, PartialEq)]
pub struct ConstraintError {
    /// 1-based character column inside the constraint string.
    pub column: usize,
    /// What went wrong.
    pub message: String,
}

impl fmt::Display for ConstraintError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "at character {}: {}", self.column, self.message)
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Num(f64),
    Ident(String),
    Op(&'static str),
    LParen,
    RParen,
    Comma,
}

fn lex(s: &str) -> Result<Vec<(usize, Tok)>, ConstraintError> {
    let chars: Vec<char> = s.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let col = i + 1;
        if c.is_whitespace() {
            i += 1;
            continue;
        }
        if c.is_ascii_digit() || (c == '.' && chars.get(i + 1).is_some_and(|d| d.is_ascii_digit()))
        {
            let start = i;
            while i < chars.len() && (chars[i].is_ascii_digit() || chars[i] == '.') {
                i += 1;
            }
            if i < chars.len() && (chars[i] == 'e' || chars[i] == 'E') {
                let save = i;
                i += 1;
                if i < chars.len() && (chars[i] == '+' || chars[i] == '-') {
                    i += 1;
                }
                if i < chars.len() && chars[i].is_ascii_digit() {
                    while i < chars.len() && chars[i].is_ascii_digit() {
                        i += 1;
                    }
                } else {
                    i = save;
                }
            }
            let text: String = chars[start..i].iter().collect();
            let v: f64 = text.parse().map_err(|_| ConstraintError {
                column: col,
                message: format!("`{text}` is not a number"),
            })?;
            out.push((col, Tok::Num(v)));
            continue;
        }
        if c.is_ascii_alphabetic() || c == '_' {
            let start = i;
            while i < chars.len() && (chars[i].is_ascii_alphanumeric() || chars[i] == '_') {
                i += 1;
            }
            out.push((col, Tok::Ident(chars[start..i].iter().collect())));
            continue;
        }
        let two: String = chars[i..(i + 2).min(chars.len())].iter().collect();
        let op2 = ["<=", ">=", "==", "!=", "&&", "||"]
            .into_iter()
            .find(|o| *o == two);
        if let Some(o) = op2 {
            out.push((col, Tok::Op(o)));
            i += 2;
            continue;
        }
        let tok = match c {
            '(' => Tok::LParen,
            ')' => Tok::RParen,
            ',' => Tok::Comma,
            '<' => Tok::Op("<"),
            '>' => Tok::Op(">"),
            '+' => Tok::Op("+"),
            '-' => Tok::Op("-"),
            '*' => Tok::Op("*"),
            '/' => Tok::Op("/"),
            '^' => Tok::Op("^"),
            '!' => Tok::Op("!"),
            _ => {
                return Err(ConstraintError {
                    column: col,
                    message: format!("unexpected character `{c}`"),
                })
            }
        };
        out.push((col, tok));
        i += 1;
    }
    Ok(out)
}

/// Deepest nesting of parentheses, calls, `not` and unary `-`/`^` a constraint may have. The
/// parser and the evaluator recurse once per level, so without a limit a long enough chain
/// (`not not not ...`) overflows the stack and aborts the process.
pub const MAX_NESTING: usize = 64;

/// Most tokens a constraint may have (operator chains nest the evaluator one level per
/// operator, so their length is bounded too).
pub const MAX_TOKENS: usize = 1000;

struct Parser<'a> {
    toks: Vec<(usize, Tok)>,
    pos: usize,
    vars: &'a [&'a str],
    end_col: usize,
    depth: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Tok> {
        self.toks.get(self.pos).map(|(_, t)| t)
    }
    fn col(&self) -> usize {
        self.toks.get(self.pos).map_or(self.end_col, |(c, _)| *c)
    }
    fn err<T>(&self, message: impl Into<String>) -> Result<T, ConstraintError> {
        Err(ConstraintError {
            column: self.col(),
            message: message.into(),
        })
    }
    /// Enters one more level of nesting ([`MAX_NESTING`] at most).
    fn enter(&mut self) -> Result<(), ConstraintError> {
        self.depth += 1;
        if self.depth > MAX_NESTING {
            return self.err(format!(
                "the constraint nests more than {MAX_NESTING} levels (parentheses, calls, `not`, unary `-` and `^` count); write it more simply"
            ));
        }
        Ok(())
    }
    fn is_word(&self, w: &str) -> bool {
        matches!(self.peek(), Some(Tok::Ident(s)) if s == w)
    }
    fn is_op(&self, o: &str) -> bool {
        matches!(self.peek(), Some(Tok::Op(s)) if *s == o)
    }

    fn or(&mut self) -> Result<Bool, ConstraintError> {
        let mut l = self.and()?;
        while self.is_word("or") || self.is_op("||") {
            self.pos += 1;
            let r = self.and()?;
            l = Bool::Or(Box::new(l), Box::new(r));
        }
        Ok(l)
    }
    fn and(&mut self) -> Result<Bool, ConstraintError> {
        let mut l = self.not()?;
        while self.is_word("and") || self.is_op("&&") {
            self.pos += 1;
            let r = self.not()?;
            l = Bool::And(Box::new(l), Box::new(r));
        }
        Ok(l)
    }
    fn not(&mut self) -> Result<Bool, ConstraintError> {
        if self.is_word("not") || self.is_op("!") {
            self.pos += 1;
            self.enter()?;
            let inner = self.not()?;
            self.depth -= 1;
            return Ok(Bool::Not(Box::new(inner)));
        }
        // a parenthesised boolean: try it, fall back to a numeric comparison
        if self.peek() == Some(&Tok::LParen) {
            let (save, depth) = (self.pos, self.depth);
            self.pos += 1;
            self.enter()?;
            if let Ok(b) = self.or() {
                if self.peek() == Some(&Tok::RParen) {
                    self.pos += 1;
                    if !self.at_cmp() && !self.at_arith() {
                        self.depth = depth;
                        return Ok(b);
                    }
                }
            }
            self.pos = save;
            self.depth = depth;
        }
        self.cmp()
    }
    fn at_cmp(&self) -> bool {
        ["<", "<=", ">", ">=", "==", "!="]
            .iter()
            .any(|o| self.is_op(o))
    }
    fn at_arith(&self) -> bool {
        ["+", "-", "*", "/", "^"].iter().any(|o| self.is_op(o))
    }
    fn cmp(&mut self) -> Result<Bool, ConstraintError> {
        let l = self.sum()?;
        let op = match self.peek() {
            Some(Tok::Op("<")) => Cmp::Lt,
            Some(Tok::Op("<=")) => Cmp::Le,
            Some(Tok::Op(">")) => Cmp::Gt,
            Some(Tok::Op(">=")) => Cmp::Ge,
            Some(Tok::Op("==")) => Cmp::Eq,
            Some(Tok::Op("!=")) => Cmp::Ne,
            _ => return self.err(
                "expected a comparison (<, <=, >, >=, ==, !=): a constraint must be true or false",
            ),
        };
        self.pos += 1;
        let r = self.sum()?;
        if self.at_cmp() {
            return self.err("comparisons do not chain; write `a < b and b < c`");
        }
        Ok(Bool::Cmp(op, l, r))
    }
    fn sum(&mut self) -> Result<Num, ConstraintError> {
        let mut l = self.prod()?;
        loop {
            let op = if self.is_op("+") {
                '+'
            } else if self.is_op("-") {
                '-'
            } else {
                return Ok(l);
            };
            self.pos += 1;
            let r = self.prod()?;
            l = Num::Bin(op, Box::new(l), Box::new(r));
        }
    }
    fn prod(&mut self) -> Result<Num, ConstraintError> {
        let mut l = self.unary()?;
        loop {
            let op = if self.is_op("*") {
                '*'
            } else if self.is_op("/") {
                '/'
            } else {
                return Ok(l);
            };
            self.pos += 1;
            let r = self.unary()?;
            l = Num::Bin(op, Box::new(l), Box::new(r));
        }
    }
    fn unary(&mut self) -> Result<Num, ConstraintError> {
        if self.is_op("-") {
            self.pos += 1;
            self.enter()?;
            let inner = self.unary()?;
            self.depth -= 1;
            return Ok(Num::Neg(Box::new(inner)));
        }
        let base = self.atom()?;
        if self.is_op("^") {
            self.pos += 1;
            self.enter()?;
            let e = self.unary()?;
            self.depth -= 1;
            return Ok(Num::Bin('^', Box::new(base), Box::new(e)));
        }
        Ok(base)
    }
    fn atom(&mut self) -> Result<Num, ConstraintError> {
        match self.peek().cloned() {
            Some(Tok::Num(v)) => {
                self.pos += 1;
                Ok(Num::Const(v))
            }
            Some(Tok::LParen) => {
                self.pos += 1;
                self.enter()?;
                let e = self.sum()?;
                if self.peek() != Some(&Tok::RParen) {
                    return self.err("expected `)`");
                }
                self.pos += 1;
                self.depth -= 1;
                Ok(e)
            }
            Some(Tok::Ident(name)) => {
                let func = match name.as_str() {
                    "abs" => Some(Func::Abs),
                    "min" => Some(Func::Min),
                    "max" => Some(Func::Max),
                    "sqrt" => Some(Func::Sqrt),
                    "exp" => Some(Func::Exp),
                    "ln" => Some(Func::Ln),
                    _ => None,
                };
                if let Some(f) = func {
                    self.pos += 1;
                    if self.peek() != Some(&Tok::LParen) {
                        return self.err(format!("expected `(` after `{name}`"));
                    }
                    self.pos += 1;
                    self.enter()?;
                    let mut args = vec![self.sum()?];
                    while self.peek() == Some(&Tok::Comma) {
                        self.pos += 1;
                        args.push(self.sum()?);
                    }
                    if self.peek() != Some(&Tok::RParen) {
                        return self.err("expected `,` or `)`");
                    }
                    self.pos += 1;
                    self.depth -= 1;
                    let want = if matches!(f, Func::Min | Func::Max) {
                        2
                    } else {
                        1
                    };
                    if args.len() != want {
                        return self.err(format!(
                            "`{name}` takes {want} argument(s), got {}",
                            args.len()
                        ));
                    }
                    return Ok(Num::Call(f, args));
                }
                match self.vars.iter().position(|v| *v == name) {
                    Some(i) => {
                        self.pos += 1;
                        Ok(Num::Var(i))
                    }
                    None => {
                        let hint = crate::suggest::did_you_mean(&name, self.vars.iter().copied());
                        self.err(format!(
                            "unknown name `{name}`; {hint}this law's constraints may use {}",
                            self.vars.join(", ")
                        ))
                    }
                }
            }
            Some(_) => self.err("expected a number, a name or `(`"),
            None => self.err("unexpected end of the constraint"),
        }
    }
}

impl Constraint {
    /// Parses `text`; `vars` are the names it may use, bound by position in [`Self::holds`].
    pub fn parse(text: &str, vars: &[&str]) -> Result<Self, ConstraintError> {
        let toks = lex(text)?;
        if let Some((col, _)) = toks.get(MAX_TOKENS) {
            return Err(ConstraintError {
                column: *col,
                message: format!(
                    "the constraint is longer than {MAX_TOKENS} numbers, names and operators; split it into several constraints"
                ),
            });
        }
        let mut p = Parser {
            toks,
            pos: 0,
            vars,
            end_col: text.chars().count() + 1,
            depth: 0,
        };
        let expr = p.or()?;
        if p.pos != p.toks.len() {
            return p.err("unexpected text after the end of the constraint");
        }
        Ok(Self {
            text: text.to_owned(),
            expr,
        })
    }

    /// Whether the point with variable values `vals` satisfies the constraint. A comparison
    /// involving NaN (e.g. `sqrt(-1)`) is false.
    pub fn holds(&self, vals: &[f64]) -> bool {
        eval_bool(&self.expr, vals)
    }
}

fn eval_num(e: &Num, vals: &[f64]) -> f64 {
    match e {
        Num::Const(v) => *v,
        Num::Var(i) => vals.get(*i).copied().unwrap_or(f64::NAN),
        Num::Neg(a) => -eval_num(a, vals),
        Num::Bin(op, a, b) => {
            let (a, b) = (eval_num(a, vals), eval_num(b, vals));
            match op {
                '+' => a + b,
                '-' => a - b,
                '*' => a * b,
                '/' => a / b,
                _ => a.powf(b),
            }
        }
        Num::Call(f, args) => {
            let a = eval_num(&args[0], vals);
            match f {
                Func::Abs => a.abs(),
                Func::Sqrt => a.sqrt(),
                Func::Exp => a.exp(),
                Func::Ln => a.ln(),
                Func::Min => a.min(eval_num(&args[1], vals)),
                Func::Max => a.max(eval_num(&args[1], vals)),
            }
        }
    }
}

fn eval_bool(e: &Bool, vals: &[f64]) -> bool {
    match e {
        Bool::Cmp(op, a, b) => {
            let (a, b) = (eval_num(a, vals), eval_num(b, vals));
            match op {
                Cmp::Lt => a < b,
                Cmp::Le => a <= b,
                Cmp::Gt => a > b,
                Cmp::Ge => a >= b,
                Cmp::Eq => a == b,
                Cmp::Ne => a != b,
            }
        }
        Bool::And(a, b) => eval_bool(a, vals) && eval_bool(b, vals),
        Bool::Or(a, b) => eval_bool(a, vals) || eval_bool(b, vals),
        Bool::Not(a) => !eval_bool(a, vals),
    }
}

impl Constraint {
    /// Indices (into the `vars` given to [`Constraint::parse`]) of the variables it uses.
    pub fn vars_used(&self) -> Vec<usize> {
        fn num(e: &Num, out: &mut Vec<usize>) {
            match e {
                Num::Const(_) => {}
                Num::Var(i) => out.push(*i),
                Num::Neg(a) => num(a, out),
                Num::Bin(_, a, b) => {
                    num(a, out);
                    num(b, out);
                }
                Num::Call(_, args) => args.iter().for_each(|a| num(a, out)),
            }
        }
        fn boolean(e: &Bool, out: &mut Vec<usize>) {
            match e {
                Bool::Cmp(_, a, b) => {
                    num(a, out);
                    num(b, out);
                }
                Bool::And(a, b) | Bool::Or(a, b) => {
                    boolean(a, out);
                    boolean(b, out);
                }
                Bool::Not(a) => boolean(a, out),
            }
        }
        let mut out = Vec::new();
        boolean(&self.expr, &mut out);
        out.sort_unstable();
        out.dedup();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V: &[&str] = &["lp1", "ld1", "k2"];

    fn holds(s: &str, v: [f64; 3]) -> bool {
        Constraint::parse(s, V).unwrap().holds(&v)
    }

    #[test]
    fn evaluates() {
        assert!(holds("lp1 > ld1", [1.0, 0.5, 0.0]));
        assert!(!holds("lp1 > ld1", [0.1, 0.5, 0.0]));
        assert!(holds(
            "lp1 + 2*ld1^2 <= 1.5 and not (k2 < 0)",
            [1.0, 0.5, 0.0]
        ));
        assert!(holds("(lp1 < 0) or abs(k2) < 1e-3", [1.0, 0.5, 1e-4]));
        assert!(holds("-lp1^2 == -(lp1^2)", [3.0, 0.0, 0.0]));
        assert!(holds("2^3^2 == 512", [0.0, 0.0, 0.0]));
        assert!(holds(
            "max(lp1, ld1) - min(lp1, ld1) < 0.6",
            [1.0, 0.5, 0.0]
        ));
        assert!(!holds("sqrt(ld1 - lp1) >= 0", [1.0, 0.5, 0.0]));
        assert!(holds("(lp1 + ld1) * 2 > 2.9", [1.0, 0.5, 0.0]));
    }

    #[test]
    fn reports_errors_with_columns() {
        let e = Constraint::parse("lp1 < lp3", V).unwrap_err();
        assert_eq!(e.column, 7);
        assert!(e.message.contains("did you mean `lp1`"), "{}", e.message);
        assert!(Constraint::parse("lp1 + 1", V)
            .unwrap_err()
            .message
            .contains("comparison"));
        assert!(Constraint::parse("0 < lp1 < 1", V)
            .unwrap_err()
            .message
            .contains("chain"));
        assert!(Constraint::parse("lp1 < (1", V).is_err());
        assert!(Constraint::parse("lp1 < 1 )", V).is_err());
        assert!(Constraint::parse("lp1 # 1", V).is_err());
        assert!(Constraint::parse("", V).is_err());
    }
}
