//! Response tables: the radiance of every code of a sensor in a CSV file
//! (`table:FILE` in the rig's `response` and on `--response`), what
//! `rhocap-agent calibrate response --model curve` writes.
//!
//! ```text
//! # comments and blank lines are skipped
//! code,radiance
//! 0,0.0123
//! 1,0.0125
//! …
//! ```
//!
//! One row per code, in order from 0, 2ⁿ rows for an n-bit sensor (1 to
//! 16 bits); radiances finite, non-negative and never decreasing from one
//! code to the next, rising somewhere. The header is optional. Every
//! refusal names the file and, where it has one, the line.

use std::path::{Path, PathBuf};

/// The header line the writer puts before the rows.
pub const HEADER: &str = "code,radiance";

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{}: {}{reason}", file.display(), line.map_or(String::new(), |l| format!("line {l}: ")))]
pub struct TableError {
    pub file: PathBuf,
    /// 1-based; `None` for the file as a whole.
    pub line: Option<usize>,
    pub reason: String,
}

/// The code bits of a table of `rows` entries, when it has 2ⁿ of them.
pub fn table_bits(rows: usize) -> Option<u8> {
    (rows.is_power_of_two() && (2..=1 << 16).contains(&rows)).then(|| rows.trailing_zeros() as u8)
}

/// One row, `code,radiance`, checked against the code it must have and
/// the radiance of the code before.
fn parse_row(text: &str, expected_code: usize, previous: Option<f32>) -> Result<f32, String> {
    let fields: Vec<&str> = text.split(',').map(str::trim).collect();
    let [code, radiance] = fields[..] else {
        return Err(format!("`{text}`: expected two fields, code,radiance"));
    };
    let code: usize = code
        .parse()
        .map_err(|_| format!("code `{code}` is not a whole number"))?;
    if code != expected_code {
        return Err(format!(
            "code {code} where {expected_code} was expected (one row per code, in order from 0)"
        ));
    }
    let value: f32 = radiance
        .parse()
        .map_err(|_| format!("radiance `{radiance}` of code {code} is not a number"))?;
    if !value.is_finite() {
        return Err(format!("radiance of code {code} is {value}, not finite"));
    }
    if value < 0.0 {
        return Err(format!("radiance of code {code} is negative ({value})"));
    }
    if let Some(p) = previous
        && value < p
    {
        return Err(format!(
            "radiance of code {code} ({value}) is below code {}'s ({p}): a response table must not decrease",
            code - 1
        ));
    }
    Ok(value)
}

/// The table in `text` (the contents of `file`).
pub fn parse_table(text: &str, file: &Path) -> Result<Vec<f32>, TableError> {
    let err = |line: Option<usize>, reason: String| TableError {
        file: file.to_owned(),
        line,
        reason,
    };
    let mut values: Vec<f32> = Vec::new();
    let mut seen_row = false;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let first = !seen_row;
        seen_row = true;
        if first && line.replace(' ', "").eq_ignore_ascii_case(HEADER) {
            continue;
        }
        if values.len() == 1 << 16 {
            return Err(err(
                Some(i + 1),
                "more than 65536 rows (a table is for codes of at most 16 bits)".into(),
            ));
        }
        let v = parse_row(line, values.len(), values.last().copied())
            .map_err(|r| err(Some(i + 1), r))?;
        values.push(v);
    }
    whole_table(&values).map_err(|r| err(None, r))?;
    Ok(values)
}

/// The rules of a table, for one built in code: 2ⁿ entries, each finite,
/// non-negative and not below the one before, the last above the first.
pub fn check_values(values: &[f32]) -> Result<(), String> {
    let mut previous = None;
    for (code, v) in values.iter().enumerate() {
        parse_row(&format!("{code},{v}"), code, previous)?;
        previous = Some(*v);
    }
    whole_table(values)
}

fn whole_table(values: &[f32]) -> Result<(), String> {
    if table_bits(values.len()).is_none() {
        return Err(format!(
            "{} rows; a table has one row per code of the sensor, 2ⁿ rows for n bits \
             (256, 1024, 4096, … 65536)",
            values.len()
        ));
    }
    if values.first() == values.last() {
        return Err("the radiance never rises from code 0 to the top code".into());
    }
    Ok(())
}

/// The table in the file at `path`.
pub fn read_table(path: &Path) -> Result<Vec<f32>, TableError> {
    let text = std::fs::read_to_string(path).map_err(|e| TableError {
        file: path.to_owned(),
        line: None,
        reason: format!("cannot read: {e}"),
    })?;
    parse_table(&text, path)
}

/// The file's text for `values` (radiance per code), with a comment
/// `about` the table above the header.
pub fn format_table(values: &[f32], about: &str) -> String {
    let mut text = String::with_capacity(values.len() * 16 + 256);
    for line in about.lines() {
        text.push_str("# ");
        text.push_str(line);
        text.push('\n');
    }
    text.push_str(HEADER);
    text.push('\n');
    for (code, v) in values.iter().enumerate() {
        // `{:e}` of an f32 writes the shortest text that reads back the same.
        text.push_str(&format!("{code},{v:e}\n"));
    }
    text
}

/// Writes `values` to `path` (beside it, then renamed over it).
pub fn write_table(path: &Path, values: &[f32], about: &str) -> Result<(), TableError> {
    let err = |e: std::io::Error| TableError {
        file: path.to_owned(),
        line: None,
        reason: format!("cannot write: {e}"),
    };
    let tmp = path.with_extension("csv.partial");
    std::fs::write(&tmp, format_table(values, about)).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(n: usize) -> Vec<f32> {
        (0..n)
            .map(|c| (c as f32 * 20.0 / n as f32).exp() * 1e-3)
            .collect()
    }

    #[test]
    fn a_written_table_reads_back_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("obs.csv");
        for n in [2, 256, 4096] {
            let values = ramp(n);
            write_table(&path, &values, "made by a test\nsecond line").unwrap();
            let back = read_table(&path).unwrap();
            assert_eq!(back.len(), n);
            assert!(
                back.iter()
                    .zip(&values)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            assert_eq!(table_bits(n), Some(n.trailing_zeros() as u8));
        }
        // Without a header or comments, with blank lines and spaces.
        let t = parse_table("0, 0\n\n1, 0.5\n2,0.5\n3 ,9\n", Path::new("t.csv")).unwrap();
        assert_eq!(t, vec![0.0, 0.5, 0.5, 9.0]);
    }

    #[test]
    fn bad_tables_are_refused_naming_the_file_and_the_line() {
        let file = Path::new("dir/obs.csv");
        let e = |text: &str| parse_table(text, file).unwrap_err().to_string();
        assert_eq!(
            e("code,radiance\n0,0\n1,0.5\n2,0.4\n3,1\n"),
            "dir/obs.csv: line 4: radiance of code 2 (0.4) is below code 1's (0.5): a response \
             table must not decrease"
        );
        assert_eq!(
            e("0,0\n1,NaN\n"),
            "dir/obs.csv: line 2: radiance of code 1 is NaN, not finite"
        );
        assert_eq!(
            e("0,0\n1,inf\n"),
            "dir/obs.csv: line 2: radiance of code 1 is inf, not finite"
        );
        assert_eq!(
            e("# c\n0,0\n2,1\n"),
            "dir/obs.csv: line 3: code 2 where 1 was expected (one row per code, in order from 0)"
        );
        assert_eq!(
            e("0,-1\n1,0\n"),
            "dir/obs.csv: line 1: radiance of code 0 is negative (-1)"
        );
        assert_eq!(
            e("0,0\n1,x\n"),
            "dir/obs.csv: line 2: radiance `x` of code 1 is not a number"
        );
        assert_eq!(
            e("0,0,1\n"),
            "dir/obs.csv: line 1: `0,0,1`: expected two fields, code,radiance"
        );
        assert!(
            e("0,0\n1,1\n2,2\n").starts_with("dir/obs.csv: 3 rows; a table has one row per code"),
            "{}",
            e("0,0\n1,1\n2,2\n")
        );
        assert_eq!(
            e("0,1\n1,1\n"),
            "dir/obs.csv: the radiance never rises from code 0 to the top code"
        );
        assert!(check_values(&[0.0, 1.0]).is_ok());
        assert_eq!(
            check_values(&[0.0, 2.0, 1.0, 3.0]).unwrap_err(),
            "radiance of code 2 (1) is below code 1's (2): a response table must not decrease"
        );
        let missing = read_table(Path::new("/nonexistent/t.csv")).unwrap_err();
        assert!(
            missing
                .to_string()
                .starts_with("/nonexistent/t.csv: cannot read")
        );
    }
}
