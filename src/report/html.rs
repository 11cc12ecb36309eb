//! The report's page: one self-contained HTML file (inline SVG and CSS, no scripts), well
//! formed as XML too, so any HTML or XML parser reads it.

use std::fmt::Write as _;

use super::{Report, Table};
use crate::choice::Choice;

/// Text safe inside an element or an attribute.
pub(super) fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn table(out: &mut String, t: &Table) {
    table_of_class(out, t, "");
}

fn table_of_class(out: &mut String, t: &Table, class: &str) {
    let class = if class.is_empty() {
        String::new()
    } else {
        format!(" class=\"{class}\"")
    };
    let _ = write!(
        out,
        "<table{class}><caption>{}</caption><thead><tr>",
        escape(&t.caption)
    );
    for h in &t.header {
        let _ = write!(out, "<th>{}</th>", escape(h));
    }
    out.push_str("</tr></thead><tbody>");
    for row in &t.rows {
        out.push_str("<tr>");
        for cell in row {
            let _ = write!(out, "<td>{}</td>", escape(cell));
        }
        out.push_str("</tr>");
    }
    out.push_str("</tbody></table>\n");
}

/// The SVG as an element to inline: without an XML declaration, if it has one.
fn inline_svg(svg: &str) -> &str {
    match svg.find("<svg") {
        Some(i) => &svg[i..],
        None => svg,
    }
}

const STYLE: &str = "body{font-family:sans-serif;max-width:1160px;margin:2em auto;padding:0 1em;color:#222}\
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}\
table{border-collapse:collapse;margin:1em 0}caption{text-align:left;font-style:italic;padding:.3em 0}\
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f4f4f4}\
td:first-child,th:first-child{text-align:left}table.provenance td{text-align:left}figure{margin:1.5em 0}figcaption{font-size:.9em;color:#555}\
svg{max-width:100%;height:auto}.files a{margin-right:1em}";

/// The page: provenance, then each part's notes, tables and plots (`svgs[i][j]` is the
/// SVG of section i's figure j).
pub(super) fn page(report: &Report, svgs: &[Vec<String>]) -> String {
    let mut out = String::from(
        "<!DOCTYPE html>\n<html xmlns=\"http://www.w3.org/1999/xhtml\" lang=\"en\">\n<head>\n<meta charset=\"utf-8\"/>\n<title>piezo-workbench report</title>\n",
    );
    let _ = writeln!(out, "<style>{STYLE}</style>\n</head>\n<body>");
    out.push_str("<h1>piezo-workbench report</h1>\n");
    let p = &report.provenance;
    let mut prov = Table {
        caption: "Provenance".into(),
        header: vec!["what".into(), "value".into()],
        rows: vec![
            vec!["session".into(), p.session.clone()],
            vec!["session SHA-256".into(), p.session_sha256.clone()],
            vec!["stage".into(), p.stage.clone()],
            vec!["workbench".into(), p.workbench.clone()],
            vec!["generated".into(), p.generated_utc.clone()],
        ],
    };
    if let Some(pl) = &p.plant {
        prov.rows.push(vec![
            "plant measured".into(),
            format!("{} on {} ({})", pl.measured_at_utc, pl.stage, pl.method),
        ]);
    }
    table_of_class(&mut out, &prov, "provenance");
    out.push_str("<p>Parts:");
    for s in &report.sections {
        let _ = write!(
            out,
            " <a href=\"#{}\">{}</a>",
            s.part.name(),
            escape(&s.title)
        );
    }
    out.push_str("</p>\n");
    for (part, why) in &report.skipped {
        let _ = writeln!(
            out,
            "<p><strong>{} skipped:</strong> {}</p>",
            part.name(),
            escape(why)
        );
    }
    for (i, s) in report.sections.iter().enumerate() {
        let _ = writeln!(
            out,
            "<section id=\"{}\">\n<h2>{}</h2>",
            s.part.name(),
            escape(&s.title)
        );
        for n in &s.notes {
            let _ = writeln!(out, "<p>{}</p>", escape(n));
        }
        for t in &s.tables {
            table(&mut out, t);
        }
        for (j, f) in s.figures.iter().enumerate() {
            let svg = svgs
                .get(i)
                .and_then(|v| v.get(j))
                .map_or("", |s| inline_svg(s));
            let name = escape(&f.name);
            let _ = writeln!(
                out,
                "<figure>\n{svg}\n<figcaption>{}. <span class=\"files\"><a href=\"{name}.svg\">{name}.svg</a><a href=\"{name}.png\">{name}.png</a><a href=\"{name}.csv\">{name}.csv</a></span></figcaption>\n</figure>",
                escape(&f.title)
            );
        }
        out.push_str("</section>\n");
    }
    out.push_str("</body>\n</html>\n");
    out
}
