//! Rendering tables as terminal text, Markdown, CSV, LaTeX and JSON.

use super::Table;
use crate::spec::Format;
use comfy_table::{presets::UTF8_FULL, ContentArrangement};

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

fn markdown(t: &Table) -> String {
    let line = |cells: &[String]| format!("| {} |\n", cells.iter().map(|c| c.replace('|', "\\|")).collect::<Vec<_>>().join(" | "));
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
