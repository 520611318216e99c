//! `index.html`, the page `report` (and so `run`) writes into a results folder, checked on a
//! copy of the committed quick study and on a synthetic label sweep: one self-contained document (its style inline, nothing
//! loaded from anywhere else) holding every table, every figure and every record's provenance.

mod common;

use std::path::Path;
use tactile_bench::models::Registry;
use tactile_bench::report::{build_tables, html, load_results, report};
use tactile_bench::runner::{run, RunOptions};
use tactile_bench::spec::Format;

const RESULTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/results");

/// Copies the folder `from` to `to` without what `report` writes (figures, the page, the
/// table files), so that the page checked below is the one `report` just wrote.
fn copy_inputs(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name == "figures" || name == html::FILE || name.starts_with("table") {
            continue;
        }
        if path.is_dir() {
            copy_inputs(&path, &to.join(&name));
        } else {
            std::fs::copy(&path, to.join(&name)).unwrap();
        }
    }
}

/// `text` as the page writes it.
fn escaped(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The page opens from the file system with no network: one inline style, no script, no
/// external style, font or image; the only URLs are the inline SVGs' XML namespaces.
fn assert_self_contained(page: &str) {
    assert!(page.starts_with("<!DOCTYPE html>\n<html lang=\"en\">"), "{}", &page[..100]);
    assert!(page.ends_with("</body>\n</html>\n"));
    assert_eq!(page.matches("<style>").count(), 1);
    for banned in ["<script", "<link", "<iframe", "@import", "url(", "src=", "@font-face"] {
        assert!(!page.contains(banned), "the page holds {banned:?}");
    }
    for (i, _) in page.match_indices("http") {
        assert!(page[i..].starts_with("http://www.w3.org/"), "an external reference: {}", &page[i..i + 80]);
    }
}

/// The SVG files of `dir/figures`, by stem.
fn svg_stems(dir: &Path) -> Vec<String> {
    let mut stems: Vec<String> = std::fs::read_dir(dir.join("figures"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "svg"))
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    stems.sort();
    stems
}

/// Every figure of `dir/figures` is on the page, inline, once, and nothing else is.
fn assert_every_figure(page: &str, dir: &Path) {
    let stems = svg_stems(dir);
    assert!(!stems.is_empty());
    assert_eq!(page.matches("<figure ").count(), stems.len(), "one figure per SVG file");
    for stem in &stems {
        assert!(page.contains(&format!("<figure id=\"figure-{}\">", escaped(stem))), "figure {stem} missing");
        assert!(page.contains(&format!("<code>figures/{}.svg</code>", escaped(stem))), "caption of {stem} missing");
        let svg = std::fs::read_to_string(dir.join(format!("figures/{stem}.svg"))).unwrap();
        assert!(page.contains(svg.trim_end()), "the SVG of {stem} is not inline");
    }
}

#[test]
fn the_quick_study_page_holds_every_table_figure_and_record() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("quick");
    copy_inputs(&Path::new(RESULTS).join("quick"), &dir);
    report(&dir, &[Format::Markdown], None).unwrap();
    let page = std::fs::read_to_string(dir.join(html::FILE)).unwrap();
    assert_self_contained(&page);

    let results = load_results(&dir).unwrap();
    let tables = build_tables(&results);
    assert_eq!(tables.len(), 6, "tables 1, 2, 3, 3b, 4, 5");
    for t in &tables {
        let section = format!("<section class=\"table\" id=\"table-{}\">", t.id);
        let at = page.find(&section).unwrap_or_else(|| panic!("table {} missing", t.id));
        let end = at + page[at..].find("</section>").unwrap();
        let body = &page[at..end];
        assert!(body.contains(&format!("<h3>Table {}: {}</h3>", t.id, escaped(&t.title))), "table {}", t.id);
        let row = |tag: &str, cells: &[String]| {
            let cells: String = cells.iter().map(|c| format!("<{tag}>{}</{tag}>", escaped(c))).collect();
            format!("<tr>{cells}</tr>")
        };
        assert!(body.contains(&format!("<thead>{}</thead>", row("th", &t.header))), "table {}: header", t.id);
        for r in &t.rows {
            assert!(body.contains(&row("td", r)), "table {}: row {r:?} missing", t.id);
        }
        assert_eq!(body.matches("<tr>").count(), t.rows.len() + 1, "table {}: header and rows, no more", t.id);
        assert!(body.contains(&escaped(&t.caption)), "table {}: caption missing", t.id);
    }

    assert_every_figure(&page, &dir);
    assert_eq!(svg_stems(&dir), svg_stems(&Path::new(RESULTS).join("quick")), "the committed figures, no more");

    assert!(page.contains(&results.manifest.spec_hash));
    for (file, r) in results.manifest.records.iter().zip(&results.records) {
        let row = page.find(&format!("<tr><td>{file}</td>")).unwrap_or_else(|| panic!("record {file} missing"));
        let row = &page[row..row + page[row..].find("</tr>").unwrap()];
        assert!(row.contains(&r.provenance.git_commit) && row.contains(&r.provenance.data_hash[..16]), "{row}");
        assert!(row.contains(&escaped(&r.provenance.machine.cpu)), "{row}");
    }
    assert!(page.contains("<td>candle-core</td>") && page.contains("<summary>The normalised spec</summary>"));

    report(&dir, &[Format::Markdown], None).unwrap();
    assert_eq!(std::fs::read_to_string(dir.join(html::FILE)).unwrap(), page, "the same records, the same page");
}

#[test]
fn a_label_sweep_page_holds_its_tables_figures_and_settings() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: sens\n{}models: [{{name: persistence}}, {{name: drift}}]\nevaluation: {{ ssim: false }}\n\
         slip: {{ forest: {{ trees: 5 }}, sweep: {{ drift_k: [0.0002, 0.0003] }} }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let page = std::fs::read_to_string(out.dir.join(html::FILE)).unwrap();
    assert_self_contained(&page);
    for id in ["S1", "S2"] {
        assert!(page.contains(&format!("<section class=\"table\" id=\"table-{id}\">")), "table {id} missing");
    }
    assert_every_figure(&page, &out.dir);
    let manifest = tactile_bench::record::SweepManifest::read(&out.dir).unwrap();
    assert_eq!(manifest.settings.len(), 2);
    for s in &manifest.settings {
        assert!(page.contains(&format!("<a href=\"{0}/index.html\">{0}</a>", s.dir)), "setting {} missing", s.dir);
        assert!(out.dir.join(&s.dir).join(html::FILE).is_file(), "the setting {} has its own page", s.dir);
    }
}
