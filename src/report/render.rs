//! Rendering tables as terminal text, Markdown, CSV, LaTeX and JSON.

use super::table::Table;
use crate::spec::Format;
use comfy_table::{
    presets::{UTF8_FULL, UTF8_FULL_CONDENSED},
    ContentArrangement,
};

/// Renders every table in one format (CSV: the tables one after another, blank-line separated).
pub fn render(tables: &[Table], format: Format) -> anyhow::Result<String> {
    Ok(match format {
        Format::Terminal => tables.iter().map(terminal).collect::<Vec<_>>().join("\n"),
        Format::Markdown => tables.iter().map(markdown).collect::<Vec<_>>().join("\n"),
        Format::Latex => tables.iter().map(latex).collect::<Vec<_>>().join("\n"),
        Format::Csv => tables.iter().map(csv).collect::<anyhow::Result<Vec<_>>>()?.join("\n"),
        Format::Json => serde_json::to_string_pretty(tables)? + "\n",
    })
}

fn terminal(t: &Table) -> String {
    let mut table = comfy_table::Table::new();
    table.load_style(UTF8_FULL).set_content_arrangement(ContentArrangement::Disabled).set_header(&t.header);
    for row in &t.rows {
        table.add_row(row);
    }
    format!("Table {}: {}\n{table}\n{}\n", t.id, t.title, t.caption)
}

/// Every table for a terminal `width` columns wide: a table wider than that is shown in
/// column groups, each repeating the key columns ([`key_columns`]: the model, and table 5's
/// slip horizon) and titled with the columns it holds; titles and captions are wrapped at
/// word boundaries and rows are not separated by rules. Every cell is shown; only the layout
/// differs from the `terminal` format (the `tables.txt` file), which keeps each table whole.
pub fn terminal_fit(tables: &[Table], width: usize) -> String {
    tables.iter().map(|t| fit_table(t, width)).collect::<Vec<_>>().join("\n")
}

/// The terminal's width for printed tables: `COLUMNS` when set to a number, else the width of
/// the terminal on stdout; `None` when stdout is not a terminal (a pipe, a file).
pub fn detect_terminal_width() -> Option<usize> {
    if let Some(n) = std::env::var("COLUMNS").ok().and_then(|c| c.trim().parse::<usize>().ok()).filter(|&n| n > 0) {
        return Some(n);
    }
    comfy_table::Table::new().width().map(usize::from)
}

/// Width of the tables printed where stdout is not a terminal (a Slurm log, `| tee`): a
/// whole table can be hundreds of columns wide, which a log viewer wraps into noise.
pub const LOG_WIDTH: usize = 120;

/// The width `run` and `report` fit their printed tables to: the terminal's
/// ([`detect_terminal_width`]), else [`LOG_WIDTH`].
pub fn printed_width() -> usize {
    detect_terminal_width().unwrap_or(LOG_WIDTH)
}

fn fit_table(t: &Table, width: usize) -> String {
    let groups = column_groups(t, width);
    let caption = wrap(&t.caption, width);
    if groups.len() == 1 {
        let title = wrap(&format!("Table {}: {}", t.id, t.title), width);
        return format!("{title}\n{}\n{caption}\n", boxed(t, &groups[0], width));
    }
    let (n, keys) = (t.header.len(), key_columns(t));
    let mut out = String::new();
    for g in &groups {
        let (first, last) = (g[keys] + 1, g[g.len() - 1] + 1);
        let title = wrap(&format!("Table {}: {} (columns {first}–{last} of {n})", t.id, t.title), width);
        out += &format!("{title}\n{}\n", boxed(t, g, width));
    }
    out + &caption + "\n"
}

/// The leading columns that name a row, repeated in every column group: the model, and in
/// table 5 (header `Slip at`) the slip horizon beside it.
fn key_columns(t: &Table) -> usize {
    if t.header.get(1).is_some_and(|h| h == "Slip at") {
        2
    } else {
        1
    }
}

/// Column indices per group: the key columns, then as many of the next as fit in `width`.
fn column_groups(t: &Table, width: usize) -> Vec<Vec<usize>> {
    let (n, keys) = (t.header.len(), key_columns(t));
    if n <= keys || rendered_width(t, &(0..n).collect::<Vec<_>>()) <= width {
        return vec![(0..n).collect()];
    }
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut group: Vec<usize> = (0..keys).collect();
    for col in keys..n {
        group.push(col);
        if group.len() > keys + 1 && rendered_width(t, &group) > width {
            group.pop();
            groups.push(std::mem::replace(&mut group, (0..keys).chain([col]).collect()));
        }
    }
    groups.push(group);
    groups
}

/// The columns `cols` of `t` box-drawn; cells wrap only where one group is still too wide.
fn boxed(t: &Table, cols: &[usize], width: usize) -> comfy_table::Table {
    let pick = |cells: &[String]| cols.iter().map(|&c| cells.get(c).cloned().unwrap_or_default()).collect::<Vec<_>>();
    let mut table = comfy_table::Table::new();
    table.load_style(UTF8_FULL_CONDENSED).set_header(pick(&t.header));
    for row in &t.rows {
        table.add_row(pick(row));
    }
    if rendered_lines_width(&table.to_string()) > width {
        table.set_content_arrangement(ContentArrangement::Dynamic).set_width(width.min(u16::MAX as usize) as u16);
    }
    table
}

fn rendered_width(t: &Table, cols: &[usize]) -> usize {
    let pick = |cells: &[String]| cols.iter().map(|&c| cells.get(c).cloned().unwrap_or_default()).collect::<Vec<_>>();
    let mut table = comfy_table::Table::new();
    table
        .load_style(UTF8_FULL_CONDENSED)
        .set_content_arrangement(ContentArrangement::Disabled)
        .set_header(pick(&t.header));
    for row in &t.rows {
        table.add_row(pick(row));
    }
    rendered_lines_width(&table.to_string())
}

/// The widest line, in characters (every character the tables use is one column wide).
fn rendered_lines_width(text: &str) -> usize {
    text.lines().map(|l| l.chars().count()).max().unwrap_or(0)
}

/// `text` wrapped at spaces into lines of at most `width` characters (a longer word keeps
/// its own line).
fn wrap(text: &str, width: usize) -> String {
    let mut lines: Vec<String> = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > width {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    lines.push(line);
    lines.join("\n")
}

fn markdown(t: &Table) -> String {
    let line = |cells: &[String]| {
        format!("| {} |\n", cells.iter().map(|c| c.replace('|', "\\|")).collect::<Vec<_>>().join(" | "))
    };
    let mut out = format!("### Table {}: {}\n\n", t.id, t.title);
    out += &line(&t.header);
    out += &format!("|{}\n", "---|".repeat(t.header.len()));
    for row in &t.rows {
        out += &line(row);
    }
    out + &format!("\n*{}*\n", t.caption)
}

/// One table as CSV: a header row and the rows, cells as formatted in the table.
pub fn csv(t: &Table) -> anyhow::Result<String> {
    let mut w = ::csv::Writer::from_writer(Vec::new());
    w.write_record(&t.header)?;
    for row in &t.rows {
        w.write_record(row)?;
    }
    Ok(String::from_utf8(w.into_inner()?)?)
}

fn tex_escape(s: &str) -> String {
    let mut out = String::new();
    for ch in s.chars() {
        match ch {
            '&' | '%' | '$' | '#' | '_' | '{' | '}' => {
                out.push('\\');
                out.push(ch);
            }
            '±' => out.push_str("$\\pm$"),
            '×' => out.push_str("$\\times$"),
            '−' => out.push('-'),
            '✓' => out.push_str("\\checkmark"),
            '‡' => out.push_str("$^\\ddagger$"),
            'Δ' => out.push_str("$\\Delta$"),
            '—' => out.push_str("--"),
            'σ' => out.push_str("$\\sigma$"),
            '·' => out.push_str("$\\cdot$"),
            _ => out.push(ch),
        }
    }
    out
}

fn latex(t: &Table) -> String {
    let row = |cells: &[String]| cells.iter().map(|c| tex_escape(c)).collect::<Vec<_>>().join(" & ") + " \\\\\n";
    let mut out = format!(
        "% Table {}: {}\n\\begin{{table}}[t]\n\\centering\n\\caption{{{}}}\n\\begin{{tabular}}{{l{}}}\n\\toprule\n",
        t.id,
        t.title,
        tex_escape(&t.title),
        "r".repeat(t.header.len().saturating_sub(1))
    );
    out += &row(&t.header);
    out += "\\midrule\n";
    for r in &t.rows {
        out += &row(r);
    }
    out + &format!(
        "\\bottomrule\n\\end{{tabular}}\n\\par\\smallskip\\footnotesize {}\n\\end{{table}}\n",
        tex_escape(&t.caption)
    )
}
