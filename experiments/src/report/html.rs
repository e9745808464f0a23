//! `index.html`: the tables and the figures of a report on one page (no scripts, no external
//! resources, so it opens from a file browser or an artifact store as it is).

use std::fmt::Write as _;
use std::path::Path;

use super::summary::{SweepSummary, TABLE_HEADER, optimum_line, row_cells};

pub fn escape(s: &str) -> String {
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

/// One block of the page, in order.
pub enum Block {
    Heading(String),
    Paragraph(String),
    /// A figure's file stem: `<stem>.svg` is shown, `<stem>.png` linked.
    Figure {
        stem: String,
        caption: String,
    },
    /// Header and rows of a table, already formatted.
    Table {
        header: Vec<String>,
        rows: Vec<Vec<String>>,
    },
    Pre(String),
    Link {
        href: String,
        text: String,
    },
}

fn table(out: &mut String, header: &[String], rows: &[Vec<String>]) {
    out.push_str("<table>\n<tr>");
    for h in header {
        let _ = write!(out, "<th>{}</th>", escape(h));
    }
    out.push_str("</tr>\n");
    for r in rows {
        out.push_str("<tr>");
        for c in r {
            let _ = write!(out, "<td>{}</td>", escape(c));
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</table>\n");
}

/// The summary tables, one per problem, as in `summary.md`.
pub fn summary_blocks(summary: &SweepSummary) -> Vec<Block> {
    let header: Vec<String> = TABLE_HEADER.iter().map(|s| s.to_string()).collect();
    let mut blocks = vec![Block::Paragraph(
        "Mean (standard deviation) over each row's finished runs (a single run: its own \
         values). Convergence: the share of runs whose evaluation configurations all lie in the \
         energy band. Gap: the trained \
         objective's distance to the reference optimiser's. Steps to convergence: the first \
         evaluation from which every later one is in band and within 2 % of the final value. \
         NH: normalised hypervolume of the in-band Pareto front."
            .into(),
    )];
    for p in &summary.problems {
        blocks.push(Block::Heading(format!("Summary: {}", p.name)));
        if let Some(line) = optimum_line(p) {
            blocks.push(Block::Paragraph(line));
        }
        blocks.push(Block::Table {
            header: header.clone(),
            rows: summary
                .rows
                .iter()
                .filter(|r| r.problem == p.name)
                .map(row_cells)
                .collect(),
        });
    }
    if !summary.unfinished.is_empty() {
        blocks.push(Block::Heading("Unfinished trials".into()));
        blocks.push(Block::Table {
            header: vec!["trial".into(), "log".into()],
            rows: summary
                .unfinished
                .iter()
                .map(|(name, dir)| vec![name.clone(), dir.join("train.log").display().to_string()])
                .collect(),
        });
    }
    blocks
}

pub fn page(title: &str, source: &Path, blocks: &[Block]) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        "<!doctype html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n\
         <style>\nbody {{ font-family: sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }}\n\
         table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}\n\
         th, td {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }}\n\
         th {{ background: #f2f2f2; }}\nfigure {{ margin: 1em 0 2em; }}\n\
         figure img {{ max-width: 100%; border: 1px solid #eee; }}\n\
         pre {{ background: #f7f7f7; padding: 0.8em; overflow-x: auto; }}\n</style>\n</head>\n<body>\n\
         <h1>{}</h1>\n<p>Source: <code>{}</code></p>\n",
        escape(title),
        escape(title),
        escape(&source.display().to_string())
    );
    for b in blocks {
        match b {
            Block::Heading(h) => {
                let _ = writeln!(out, "<h2>{}</h2>", escape(h));
            }
            Block::Paragraph(p) => {
                let _ = writeln!(out, "<p>{}</p>", escape(p));
            }
            Block::Figure { stem, caption } => {
                let (stem, caption) = (escape(stem), escape(caption));
                let _ = writeln!(
                    out,
                    "<figure><img src=\"{stem}.svg\" alt=\"{caption}\">\
                     <figcaption>{caption} (<a href=\"{stem}.png\">PNG</a>, \
                     <a href=\"{stem}.svg\">SVG</a>)</figcaption></figure>"
                );
            }
            Block::Table { header, rows } => table(&mut out, header, rows),
            Block::Pre(text) => {
                let _ = writeln!(out, "<pre>{}</pre>", escape(text));
            }
            Block::Link { href, text } => {
                let _ = writeln!(
                    out,
                    "<p><a href=\"{}\">{}</a></p>",
                    escape(href),
                    escape(text)
                );
            }
        }
    }
    out.push_str("</body>\n</html>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped() {
        let html = page(
            "a <b> & 'c'",
            Path::new("/x"),
            &[Block::Pre("<script>".into())],
        );
        assert!(!html.contains("<script>"));
        assert!(html.contains("&lt;script&gt;"));
        assert!(html.contains("a &lt;b&gt; &amp; &#39;c&#39;"));
    }
}
