//! Benchmark figures and the report every `flexrec bench` prints.
//!
//! A benchmark lives in the crate it measures and returns a [`Report`]: sections of text lines
//! and [`Figure`]s. A figure carries its unit and, where the project has one, its [`Target`]; a
//! figure that could not be measured has no value and is printed as `unknown` with the reason,
//! never as 0. [`Report::missed`] lists the targets missed, so the command line exits non-zero
//! when there is one.

use std::fmt::Write as _;

/// What a figure must reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// At least this value.
    AtLeast(f64),
    /// At most this value.
    AtMost(f64),
}

impl Target {
    /// Whether `value` meets the target.
    pub fn met_by(&self, value: f64) -> bool {
        match *self {
            Target::AtLeast(t) => value >= t,
            Target::AtMost(t) => value <= t,
        }
    }

    fn describe(&self, unit: &str) -> String {
        let (op, t) = match *self {
            Target::AtLeast(t) => (">=", t),
            Target::AtMost(t) => ("<=", t),
        };
        format!("{op} {}{}", number(t), unit_suffix(unit))
    }
}

/// How a figure stands against its target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Measured and meets the target.
    Met,
    /// Measured and misses the target.
    Missed,
    /// Has a target but could not be measured.
    Unknown,
    /// A figure without a target (context).
    NoTarget,
}

/// One measured figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// What was measured, e.g. `replay to .rrd`.
    pub name: String,
    /// The value, or `None` when it could not be measured.
    pub value: Option<f64>,
    /// Unit, e.g. `x real time`, `ms`, `%` (empty for a pure number).
    pub unit: String,
    /// The target, if the figure has one.
    pub target: Option<Target>,
    /// Why the value is unknown, or a remark printed after the figure.
    pub note: String,
}

impl Figure {
    /// A measured figure without a target.
    pub fn new(name: impl Into<String>, value: f64, unit: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            value: value.is_finite().then_some(value),
            unit: unit.into(),
            target: None,
            note: if value.is_finite() {
                String::new()
            } else {
                format!("not a number ({value})")
            },
        }
    }
    /// A figure that may be unknown: `None` is printed as `unknown` with `why`.
    pub fn maybe(
        name: impl Into<String>,
        value: Option<f64>,
        unit: impl Into<String>,
        why: impl Into<String>,
    ) -> Self {
        let value = value.filter(|v| v.is_finite());
        Self {
            name: name.into(),
            value,
            unit: unit.into(),
            target: None,
            note: if value.is_none() {
                why.into()
            } else {
                String::new()
            },
        }
    }
    /// Sets the target. Default: none.
    pub fn target(mut self, target: Target) -> Self {
        self.target = Some(target);
        self
    }
    /// Adds a remark printed after the figure. Default: none.
    pub fn note(mut self, note: impl Into<String>) -> Self {
        let note = note.into();
        if self.note.is_empty() {
            self.note = note;
        } else {
            self.note = format!("{}; {note}", self.note);
        }
        self
    }
    /// How the figure stands against its target.
    pub fn verdict(&self) -> Verdict {
        match (self.target, self.value) {
            (None, _) => Verdict::NoTarget,
            (Some(_), None) => Verdict::Unknown,
            (Some(t), Some(v)) if t.met_by(v) => Verdict::Met,
            (Some(_), Some(_)) => Verdict::Missed,
        }
    }
    fn render(&self) -> String {
        let value = match self.value {
            Some(v) => format!("{}{}", number(v), unit_suffix(&self.unit)),
            None => "unknown".to_string(),
        };
        let mut line = format!("{:<44} {value:>16}", self.name);
        if let Some(t) = self.target {
            let verdict = match self.verdict() {
                Verdict::Met => "met",
                Verdict::Missed => "MISSED",
                Verdict::Unknown => "UNKNOWN",
                Verdict::NoTarget => "",
            };
            let _ = write!(line, "  (target {}) {verdict}", t.describe(&self.unit));
        }
        if !self.note.is_empty() {
            let _ = write!(line, "  [{}]", self.note);
        }
        line
    }
}

fn unit_suffix(unit: &str) -> String {
    match unit {
        "" => String::new(),
        "%" | "x" => unit.to_string(),
        u => format!(" {u}"),
    }
}

/// A number with as many decimals as its size needs (4 significant digits, at most 6 decimals).
fn number(v: f64) -> String {
    let a = v.abs();
    let decimals = if a == 0.0 || a >= 1000.0 {
        0
    } else if a >= 100.0 {
        1
    } else if a >= 10.0 {
        2
    } else if a >= 1.0 {
        3
    } else {
        ((-a.log10()).floor() as usize + 3).min(6)
    };
    format!("{v:.decimals$}")
}

/// One row of a section.
#[derive(Debug, Clone, PartialEq)]
pub enum Row {
    /// A line of text (context, a table row).
    Text(String),
    /// A figure.
    Figure(Figure),
}

/// A titled part of a report.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Section {
    /// Title.
    pub title: String,
    /// Rows in print order.
    pub rows: Vec<Row>,
}

impl Section {
    /// An empty section titled `title`.
    pub fn new(title: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            rows: Vec::new(),
        }
    }
    /// Adds a line of text.
    pub fn text(&mut self, line: impl Into<String>) -> &mut Self {
        self.rows.push(Row::Text(line.into()));
        self
    }
    /// Adds a figure.
    pub fn figure(&mut self, figure: Figure) -> &mut Self {
        self.rows.push(Row::Figure(figure));
        self
    }
    /// The figures of this section.
    pub fn figures(&self) -> impl Iterator<Item = &Figure> {
        self.rows.iter().filter_map(|r| match r {
            Row::Figure(f) => Some(f),
            Row::Text(_) => None,
        })
    }
}

/// What a benchmark measured.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Report {
    /// The benchmark, e.g. `bench replay`.
    pub title: String,
    /// Sections in print order.
    pub sections: Vec<Section>,
}

impl Report {
    /// An empty report titled `title`.
    pub fn new(title: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            sections: Vec::new(),
        }
    }
    /// Starts a new section and returns it.
    pub fn section(&mut self, title: impl Into<String>) -> &mut Section {
        self.sections.push(Section::new(title));
        let last = self.sections.len() - 1;
        &mut self.sections[last]
    }
    /// Every figure, in print order.
    pub fn figures(&self) -> impl Iterator<Item = &Figure> {
        self.sections.iter().flat_map(|s| s.figures())
    }
    /// The figures whose target was missed.
    pub fn missed(&self) -> Vec<&Figure> {
        self.figures()
            .filter(|f| f.verdict() == Verdict::Missed)
            .collect()
    }
    /// The figures with a target that could not be measured.
    pub fn unknown(&self) -> Vec<&Figure> {
        self.figures()
            .filter(|f| f.verdict() == Verdict::Unknown)
            .collect()
    }
    /// The report as text: sections, rows, then one line counting targets met, missed, unknown.
    pub fn render(&self) -> String {
        let mut out = String::new();
        for s in &self.sections {
            if !s.title.is_empty() {
                let _ = writeln!(out, "\n{}", s.title);
            }
            for r in &s.rows {
                match r {
                    Row::Text(t) => {
                        let _ = writeln!(out, "  {t}");
                    }
                    Row::Figure(f) => {
                        let _ = writeln!(out, "  {}", f.render());
                    }
                }
            }
        }
        let targets = self.figures().filter(|f| f.target.is_some()).count();
        let missed = self.missed();
        let unknown = self.unknown();
        let _ = writeln!(
            out,
            "\n{}: {} of {targets} targets met, {} missed, {} unknown",
            self.title,
            targets - missed.len() - unknown.len(),
            missed.len(),
            unknown.len()
        );
        for f in missed {
            let _ = writeln!(out, "  missed: {}", f.render().trim());
        }
        for f in unknown {
            let _ = writeln!(out, "  unknown: {}", f.render().trim());
        }
        out
    }
}

/// The `q` quantile (0..=1) of `values` by linear interpolation; `None` when empty.
pub fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (pos - lo as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdicts_and_counts() {
        let mut r = Report::new("bench test");
        r.section("speed")
            .figure(Figure::new("fast", 6.0, "x").target(Target::AtLeast(5.0)))
            .figure(Figure::new("slow", 2.0, "x").target(Target::AtLeast(5.0)))
            .figure(Figure::maybe("cpu", None, "s", "no /proc").target(Target::AtMost(1.0)))
            .figure(Figure::new("context", 3.0, "MiB"))
            .text("a line");
        assert_eq!(r.missed().len(), 1);
        assert_eq!(r.unknown().len(), 1);
        let text = r.render();
        assert!(
            text.contains("1 of 3 targets met, 1 missed, 1 unknown"),
            "{text}"
        );
        assert!(
            text.contains("unknown") && text.contains("no /proc"),
            "{text}"
        );
        assert!(text.contains("MISSED"), "{text}");
        assert!(!text.contains(" 0.000 s"), "unknown printed as 0: {text}");
    }

    #[test]
    fn non_finite_values_are_unknown() {
        let f = Figure::new("x", f64::NAN, "ms").target(Target::AtMost(1.0));
        assert_eq!(f.verdict(), Verdict::Unknown);
    }

    #[test]
    fn quantiles_interpolate() {
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), Some(2.0));
        assert_eq!(quantile(&[0.0, 10.0], 0.25), Some(2.5));
    }
}
