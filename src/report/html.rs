//! `index.html`: a results folder on one page, to open from the file system in any browser
//! without a server or a network. It holds the tables, the figures (their SVG files, inline)
//! and the run's provenance; its style is inline and it loads nothing from anywhere else.
//!
//! The page is a function of the folder's files alone, so `run` and `report` write the same
//! bytes from the same records.

use super::results::Results;
use super::table::Table;
use crate::record::SweepManifest;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// File name of the page inside a results folder.
pub const FILE: &str = "index.html";

/// The style of the page: system fonts, tables that scroll sideways when wide.
const STYLE: &str =
    "body { font-family: system-ui, sans-serif; color: #222; max-width: 72rem; margin: 2rem auto; padding: 0 1rem; }
h1 { margin-bottom: 0.2rem; }
nav a { margin-right: 0.8rem; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; margin: 0.5rem 0; font-size: 0.9rem; }
th, td { border: 1px solid #ccc; padding: 0.2rem 0.5rem; text-align: right; white-space: nowrap; }
th:first-child, td:first-child { text-align: left; }
thead th { background: #f2f2f2; }
.caption { color: #555; font-size: 0.85rem; max-width: 60rem; }
figure { margin: 1.5rem 0; }
figure svg { max-width: 100%; height: auto; }
figcaption, dt { color: #555; font-size: 0.85rem; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.2rem 1rem; }
dd { margin: 0; }
code, pre { font-size: 0.85rem; }
pre { background: #f6f6f6; padding: 0.5rem; overflow-x: auto; }
";

/// The page of a study's results folder: `tables` and the figures `figures` (file stems
/// relative to `dir`, e.g. `figures/prediction-actp`, whose `.svg` is embedded), with the
/// provenance of the manifest and records in `results`.
pub fn study_page(dir: &Path, results: &Results, tables: &[Table], figures: &[String]) -> anyhow::Result<String> {
    let manifest = &results.manifest;
    let spec = &manifest.spec;
    let seeds = spec.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    let mut facts = vec![
        ("spec", manifest.spec_name.clone()),
        ("spec hash", manifest.spec_hash.clone()),
        ("seeds", seeds),
        ("device", spec.device.clone().unwrap_or_else(|| "cpu".into())),
        ("models", manifest.models.join(", ")),
        ("records", manifest.records.len().to_string()),
    ];
    for (model, reason) in &manifest.not_registered {
        facts.push(("not run", format!("{model}: {reason}")));
    }
    let mut provenance = definition_list(&facts);
    provenance += &records_table(results);
    provenance += &crates_table(results);
    provenance += &spec_yaml(spec)?;
    let title = format!("tactile-bench: {}", manifest.spec_name);
    page(&title, &manifest.description, tables, &figures_html(dir, figures)?, &provenance)
}

/// The page of a label-sensitivity study's folder: the sweep's `tables` and `figures`, and
/// its settings, each linked to its own folder's page.
pub fn sweep_page(
    dir: &Path,
    manifest: &SweepManifest,
    tables: &[Table],
    figures: &[String],
) -> anyhow::Result<String> {
    let facts = [
        ("spec", manifest.spec_name.clone()),
        ("spec hash", manifest.spec_hash.clone()),
        ("label settings", manifest.settings.len().to_string()),
    ];
    let mut provenance = definition_list(&facts);
    provenance += "<h3>Label settings</h3>\n<div class=\"scroll\"><table>\n<thead><tr><th>#</th><th>folder</th><th>drift k (mm)</th><th>threshold h (mm)</th><th>reset level (mm)</th><th>the spec's own</th></tr></thead>\n<tbody>\n";
    for (i, s) in manifest.settings.iter().enumerate() {
        let folder = escape(&s.dir);
        provenance += &format!(
            "<tr><td>{}</td><td><a href=\"{folder}/{FILE}\">{folder}</a></td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td><td>{}</td></tr>\n",
            i + 1,
            s.drift_k * 1e3,
            s.threshold_h * 1e3,
            s.reset_level * 1e3,
            if s.is_default { "yes" } else { "" }
        );
    }
    provenance += "</tbody></table></div>\n";
    provenance += &spec_yaml(&manifest.spec)?;
    let title = format!("tactile-bench: {} (label sensitivity)", manifest.spec_name);
    page(&title, &manifest.description, tables, &figures_html(dir, figures)?, &provenance)
}

/// Writes `html` atomically as `dir/index.html`.
pub fn write(dir: &Path, html: &str) -> anyhow::Result<()> {
    let path = dir.join(FILE);
    crate::common::write_atomic(&path, html.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// The whole document: title, description, a table of contents, then the tables, the
/// figures and the provenance.
fn page(title: &str, description: &str, tables: &[Table], figures: &str, provenance: &str) -> anyhow::Result<String> {
    let mut html = format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{}</title>\n<style>\n{STYLE}</style>\n</head>\n<body>\n<h1>{}</h1>\n<p>{}</p>\n<nav>",
        escape(title),
        escape(title),
        escape(description)
    );
    for t in tables {
        html += &format!("<a href=\"#table-{}\">Table {}</a>", escape(&t.id), escape(&t.id));
    }
    html += "<a href=\"#figures\">Figures</a><a href=\"#provenance\">Provenance</a></nav>\n";
    html += "<section id=\"tables\">\n<h2>Tables</h2>\n";
    for t in tables {
        html += &table_html(t);
    }
    html += "</section>\n<section id=\"figures\">\n<h2>Figures</h2>\n";
    html += figures;
    html += "</section>\n<section id=\"provenance\">\n<h2>Provenance</h2>\n";
    html += provenance;
    html += "</section>\n</body>\n</html>\n";
    Ok(html)
}

/// One table of the report: its title, header, rows and caption.
fn table_html(t: &Table) -> String {
    let cells =
        |tag: &str, row: &[String]| row.iter().map(|c| format!("<{tag}>{}</{tag}>", escape(c))).collect::<String>();
    let mut out = format!(
        "<section class=\"table\" id=\"table-{}\">\n<h3>Table {}: {}</h3>\n<div class=\"scroll\"><table>\n<thead><tr>{}</tr></thead>\n<tbody>\n",
        escape(&t.id),
        escape(&t.id),
        escape(&t.title),
        cells("th", &t.header)
    );
    for row in &t.rows {
        out += &format!("<tr>{}</tr>\n", cells("td", row));
    }
    out + &format!("</tbody></table></div>\n<p class=\"caption\">{}</p>\n</section>\n", escape(&t.caption))
}

/// Every figure, its SVG file inline, captioned with its files.
fn figures_html(dir: &Path, stems: &[String]) -> anyhow::Result<String> {
    let mut out = String::new();
    for stem in stems {
        let path = dir.join(format!("{stem}.svg"));
        let svg = std::fs::read_to_string(&path)
            .map_err(|e| anyhow::anyhow!("{}: cannot read the figure for {FILE} ({e})", path.display()))?;
        let id = stem.rsplit('/').next().unwrap_or(stem);
        out += &format!(
            "<figure id=\"figure-{}\">\n{}\n<figcaption><code>{}.svg</code>, <code>{}.png</code></figcaption>\n</figure>\n",
            escape(id),
            svg.trim_end(),
            escape(stem),
            escape(stem)
        );
    }
    Ok(out)
}

/// `(term, value)` pairs as a definition list.
fn definition_list(facts: &[(&str, String)]) -> String {
    let items: String =
        facts.iter().map(|(term, value)| format!("<dt>{}</dt><dd>{}</dd>\n", escape(term), escape(value))).collect();
    format!("<dl>\n{items}</dl>\n")
}

/// Per record: the cell, the code and data it was computed from, the machine and its times.
fn records_table(results: &Results) -> String {
    let mut out = String::from(
        "<h3>Records</h3>\n<div class=\"scroll\"><table>\n<thead><tr><th>record</th><th>git commit</th><th>data hash</th><th>data</th><th>machine</th><th>written (UTC)</th><th>train (s)</th><th>evaluate (s)</th><th>weights</th></tr></thead>\n<tbody>\n",
    );
    for (file, r) in results.manifest.records.iter().zip(&results.records) {
        let p = &r.provenance;
        let m = &p.machine;
        let device = m.device.as_deref().map(|d| format!(", {d}")).unwrap_or_default();
        let machine = format!("{}, {} cores, {} threads, {}{device}", m.cpu, m.cores, m.threads, m.os);
        let cells = [
            file.clone(),
            p.git_commit.clone(),
            p.data_hash.chars().take(16).collect(),
            p.data_source.clone(),
            machine,
            utc(p.created_unix),
            format!("{:.1}", r.timings.train_s),
            format!("{:.1}", r.timings.eval_s),
            p.weights.clone().unwrap_or_else(|| "–".into()),
        ];
        out += &format!("<tr>{}</tr>\n", cells.iter().map(|c| format!("<td>{}</td>", escape(c))).collect::<String>());
    }
    out + "</tbody></table></div>\n"
}

/// The versions of tactile-bench and of the crates that compute the numbers, over all
/// records (several versions of one crate are listed together).
fn crates_table(results: &Results) -> String {
    let mut versions: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    for p in results.records.iter().map(|r| &r.provenance) {
        versions.entry("tactile-bench").or_default().insert(&p.crate_version);
        for (name, version) in &p.crates {
            versions.entry(name).or_default().insert(version);
        }
    }
    let mut out = String::from(
        "<h3>Crate versions</h3>\n<table>\n<thead><tr><th>crate</th><th>version</th></tr></thead>\n<tbody>\n",
    );
    for (name, v) in versions {
        let v = v.into_iter().collect::<Vec<_>>().join(", ");
        out += &format!("<tr><td>{}</td><td>{}</td></tr>\n", escape(name), escape(&v));
    }
    out + "</tbody></table>\n"
}

/// The normalised spec as YAML, folded away.
fn spec_yaml(spec: &crate::spec::Spec) -> anyhow::Result<String> {
    let yaml = serde_yaml_ng::to_string(spec)?;
    Ok(format!("<details>\n<summary>The normalised spec</summary>\n<pre>{}</pre>\n</details>\n", escape(&yaml)))
}

/// `unix` seconds as `YYYY-MM-DD HH:MM` in UTC (the civil-from-days algorithm of Howard
/// Hinnant's date library).
fn utc(unix: u64) -> String {
    let (days, secs) = ((unix / 86_400) as i64, unix % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}", secs / 3_600, secs % 3_600 / 60)
}

/// `text` with the characters HTML gives a meaning escaped.
fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            _ => out.push(ch),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_match_known_instants() {
        assert_eq!(utc(0), "1970-01-01 00:00");
        assert_eq!(utc(951_782_400), "2000-02-29 00:00");
        assert_eq!(utc(1_798_761_599), "2026-12-31 23:59");
    }

    #[test]
    fn a_table_is_escaped_and_whole() {
        let t = Table {
            id: "3b".into(),
            title: "A < B".into(),
            header: vec!["Model".into(), "MAE & more".into()],
            rows: vec![vec!["ACTP".into(), "0.1 ± 0.2".into()], vec!["\"x\"".into(), "<b>".into()]],
            caption: "note".into(),
        };
        let html = table_html(&t);
        assert!(html.contains("id=\"table-3b\"") && html.contains("<h3>Table 3b: A &lt; B</h3>"), "{html}");
        assert!(html.contains("<th>MAE &amp; more</th>") && html.contains("<td>0.1 ± 0.2</td>"), "{html}");
        assert!(html.contains("<td>&quot;x&quot;</td><td>&lt;b&gt;</td>") && !html.contains("<b>"), "{html}");
        assert_eq!(html.matches("<tr>").count(), 3);
    }
}
