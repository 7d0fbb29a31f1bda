//! A small table of benchmark results written as CSV (RFC 4180 quoting) and as a
//! Markdown pipe table, with the same columns in the same order.

use std::fmt::Write as _;

/// Column names and rows of already formatted cells.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    pub fn new(columns: &[&str]) -> Table {
        Table {
            columns: columns.iter().map(|c| c.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    /// Append a row; it must have one cell per column.
    pub fn push(&mut self, row: Vec<String>) {
        assert_eq!(
            row.len(),
            self.columns.len(),
            "row of {} cells for {} columns",
            row.len(),
            self.columns.len()
        );
        self.rows.push(row);
    }

    pub fn to_csv(&self) -> String {
        let cell = |c: &str| {
            if c.contains([',', '"', '\n', '\r']) {
                format!("\"{}\"", c.replace('"', "\"\""))
            } else {
                c.to_owned()
            }
        };
        let mut s = String::new();
        for r in std::iter::once(&self.columns).chain(&self.rows) {
            let _ = writeln!(s, "{}", r.iter().map(|c| cell(c)).collect::<Vec<_>>().join(","));
        }
        s
    }

    pub fn to_markdown(&self) -> String {
        let cell = |c: &str| c.replace('|', "\\|");
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| {} |",
            self.columns.iter().map(|c| cell(c)).collect::<Vec<_>>().join(" | ")
        );
        let _ = writeln!(
            s,
            "|{}|",
            self.columns.iter().map(|_| "---").collect::<Vec<_>>().join("|")
        );
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.iter().map(|c| cell(c)).collect::<Vec<_>>().join(" | "));
        }
        s
    }
}

/// Parse CSV as written by [`Table::to_csv`] (quoted cells, doubled quotes); the first
/// line is the header. Used by tests and by anyone post-processing a report.
pub fn parse_csv(text: &str) -> Result<Table, String> {
    let mut records: Vec<Vec<String>> = Vec::new();
    let mut record = Vec::new();
    let mut cell = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    while let Some(ch) = chars.next() {
        match (quoted, ch) {
            (true, '"') if chars.peek() == Some(&'"') => {
                chars.next();
                cell.push('"');
            }
            (true, '"') => quoted = false,
            (true, c) => cell.push(c),
            (false, '"') if cell.is_empty() => quoted = true,
            (false, ',') => record.push(std::mem::take(&mut cell)),
            (false, '\n') => {
                record.push(std::mem::take(&mut cell));
                records.push(std::mem::take(&mut record));
            }
            (false, '\r') => {}
            (false, c) => cell.push(c),
        }
    }
    if quoted {
        return Err("CSV ends inside a quoted cell".into());
    }
    if !cell.is_empty() || !record.is_empty() {
        record.push(cell);
        records.push(record);
    }
    let mut it = records.into_iter();
    let columns = it.next().ok_or("CSV has no header line")?;
    let rows: Vec<Vec<String>> = it.collect();
    for (i, r) in rows.iter().enumerate() {
        if r.len() != columns.len() {
            return Err(format!(
                "CSV line {} has {} cells, the header {}",
                i + 2,
                r.len(),
                columns.len()
            ));
        }
    }
    Ok(Table { columns, rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Table {
        let mut t = Table::new(&["method", "n", "note"]);
        t.push(vec!["riemann".into(), "4".into(), "plain".into()]);
        t.push(vec![
            "gauss".into(),
            "8".into(),
            "has, comma and \"quotes\" | pipe".into(),
        ]);
        t
    }

    #[test]
    fn csv_round_trips() {
        let t = sample();
        let csv = t.to_csv();
        assert_eq!(csv.lines().next(), Some("method,n,note"));
        assert_eq!(parse_csv(&csv).unwrap(), t);
    }

    #[test]
    fn markdown_has_header_rule_and_escaped_pipes() {
        let md = sample().to_markdown();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines.len(), 4);
        assert_eq!(lines[0], "| method | n | note |");
        assert_eq!(lines[1], "|---|---|---|");
        assert!(lines[3].contains("\\| pipe"));
        assert_eq!(lines[3].matches(" | ").count(), 2);
    }

    #[test]
    fn ragged_csv_is_an_error() {
        assert!(parse_csv("a,b\n1\n").unwrap_err().contains("line 2"));
        assert!(parse_csv("a\n\"open\n").is_err());
    }

    #[test]
    #[should_panic(expected = "row of 1 cells for 3 columns")]
    fn short_row_is_refused() {
        Table::new(&["a", "b", "c"]).push(vec!["x".into()]);
    }
}
