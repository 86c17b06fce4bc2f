//! A closed-loop evaluation as one static HTML page: the success table (per task, 95% Wilson
//! intervals, baselines beside the policy), a success chart, and per episode the observation, the
//! imagined future and the executed rollout side by side. No server and no network: the page
//! links the evaluation's own files by relative path and plays its H.264 MP4s in the browser.
//!
//! Reads `results.json` as the Meta-World evaluation script writes it (`tasks.{task}.episode_results`).

use crate::video::chart::{render_bars, Bar};
use crate::{Error, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Component, Path, PathBuf};

/// z of a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;
/// The chart written beside the page.
pub const CHART_FILE: &str = "success.png";

/// One evaluation's `results.json` (fields the report reads; others are kept by the script).
#[derive(Debug, Clone, Deserialize)]
pub struct EvalResults {
    #[serde(default)]
    pub policy: String,
    pub tasks: BTreeMap<String, TaskResults>,
    #[serde(default)]
    pub latency_ms: Option<Latency>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Latency {
    pub median: f64,
    pub p90: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TaskResults {
    pub episodes: usize,
    pub successes: usize,
    #[serde(default)]
    pub episode_results: Vec<Episode>,
}

/// One episode; the media paths are relative to the evaluation directory.
#[derive(Debug, Clone, Deserialize)]
pub struct Episode {
    pub placement: usize,
    pub success: bool,
    #[serde(default)]
    pub steps: Option<usize>,
    #[serde(default)]
    pub instruction: Option<String>,
    /// The executed rollout (MP4).
    #[serde(default)]
    pub video: Option<String>,
    /// The imagined future from the episode's first observation (MP4).
    #[serde(default)]
    pub imagined: Option<String>,
    /// The first camera frame (PNG/JPEG).
    #[serde(default)]
    pub observation: Option<String>,
    #[serde(default)]
    pub motion_similarity: Option<f64>,
    #[serde(default)]
    pub confidence: Option<f64>,
}

/// The 95% Wilson score interval of `k` successes in `n` trials.
pub fn wilson_interval(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Reads `DIR/results.json`.
pub fn read_results(dir: &Path) -> Result<EvalResults> {
    let path = dir.join("results.json");
    let text = crate::error::read_to_string(&path)?;
    serde_json::from_str(&text).map_err(|e| {
        Error::msg(format!(
            "{}: not an evaluation results file (expected `tasks.<task>.episodes/successes`): {e}",
            path.display()
        ))
    })
}

/// The page's path to `target`, relative to the page's directory `from`.
fn relative(from: &Path, target: &Path) -> String {
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let (from, target) = (abs(from), abs(target));
    let f: Vec<Component> = from.components().collect();
    let t: Vec<Component> = target.components().collect();
    let common = f.iter().zip(&t).take_while(|(a, b)| a == b).count();
    let mut rel = PathBuf::new();
    for _ in common..f.len() {
        rel.push("..");
    }
    for c in &t[common..] {
        rel.push(c.as_os_str());
    }
    rel.to_string_lossy().replace('\\', "/")
}

fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c if c.is_control() => {}
            c => o.push(c),
        }
    }
    o
}

/// The executed video of an episode: the recorded path, else the evaluation script's naming.
fn executed_video(dir: &Path, task: &str, ep: &Episode) -> Option<PathBuf> {
    if let Some(v) = &ep.video {
        return Some(dir.join(v));
    }
    let outcome = if ep.success { "success" } else { "fail" };
    let p = dir
        .join("videos")
        .join(format!("{task}_ep{:02}_{outcome}.mp4", ep.placement));
    p.is_file().then_some(p)
}

fn pct(x: f64) -> String {
    format!("{:.0}%", 100.0 * x)
}

/// What `write_report` produced.
#[derive(Debug, Clone)]
pub struct ReportSummary {
    pub page: PathBuf,
    pub chart: PathBuf,
    pub episodes: usize,
    pub videos: usize,
    /// Media files named by the results that do not exist (shown as missing on the page).
    pub missing: Vec<PathBuf>,
}

/// A named evaluation shown in the success table (the policy first, then the baselines).
pub struct Column {
    pub name: String,
    pub results: EvalResults,
}

fn success_row(k: usize, n: usize) -> String {
    let (lo, hi) = wilson_interval(k, n);
    let rate = if n == 0 { 0.0 } else { k as f64 / n as f64 };
    format!(
        "<td>{k} / {n}</td><td><b>{}</b> <span class=ci>[{}, {}]</span></td>",
        pct(rate),
        pct(lo),
        pct(hi)
    )
}

fn success_table(cols: &[Column]) -> String {
    let mut tasks: Vec<&String> = Vec::new();
    for c in cols {
        for t in c.results.tasks.keys() {
            if !tasks.contains(&t) {
                tasks.push(t);
            }
        }
    }
    let mut h = String::from("<table class=success><thead><tr><th>task</th>");
    for c in cols {
        let _ = write!(
            h,
            "<th colspan=2>{} <span class=ci>(successes, rate [95% Wilson])</span></th>",
            esc(&c.name)
        );
    }
    h.push_str("</tr></thead><tbody>");
    let mut totals = vec![(0usize, 0usize); cols.len()];
    for t in &tasks {
        let _ = write!(h, "<tr><td>{}</td>", esc(t));
        for (c, tot) in cols.iter().zip(totals.iter_mut()) {
            match c.results.tasks.get(*t) {
                Some(r) => {
                    h.push_str(&success_row(r.successes, r.episodes));
                    tot.0 += r.successes;
                    tot.1 += r.episodes;
                }
                None => h.push_str("<td colspan=2>-</td>"),
            }
        }
        h.push_str("</tr>");
    }
    h.push_str("<tr class=total><td>all tasks</td>");
    for (k, n) in &totals {
        h.push_str(&success_row(*k, *n));
    }
    h.push_str("</tr></tbody></table>");
    h
}

fn media(
    kind: &str,
    page_dir: &Path,
    path: Option<&PathBuf>,
    missing: &mut Vec<PathBuf>,
) -> String {
    let Some(p) = path else {
        return format!("<div class=\"media none\">no {kind}</div>");
    };
    if !p.is_file() {
        missing.push(p.clone());
        return format!("<div class=\"media none\">{kind} missing</div>");
    }
    let src = esc(&relative(page_dir, p));
    if kind == "observation" {
        format!("<figure><img src=\"{src}\" alt=observation><figcaption>observation</figcaption></figure>")
    } else {
        format!(
            "<figure><video src=\"{src}\" controls muted loop playsinline preload=auto></video>\
             <figcaption>{kind} <span class=status>loading</span></figcaption></figure>"
        )
    }
}

/// Writes the report page for the evaluation in `dir` to `page` (and the chart beside it);
/// `baselines` are other evaluations (e.g. the expert, the mean action) shown in the table.
pub fn write_report(dir: &Path, page: &Path, baselines: Vec<Column>) -> Result<ReportSummary> {
    let results = read_results(dir)?;
    let page_dir = page
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    std::fs::create_dir_all(&page_dir).map_err(|e| Error::io(&page_dir, e))?;
    let name = if results.policy.is_empty() {
        "policy".to_string()
    } else {
        results.policy.clone()
    };
    let mut cols = vec![Column {
        name: name.clone(),
        results: results.clone(),
    }];
    cols.extend(baselines);

    let bars: Vec<(String, usize, usize)> = results
        .tasks
        .iter()
        .map(|(t, r)| (t.clone(), r.successes, r.episodes))
        .collect();
    let bar_refs: Vec<Bar> = bars
        .iter()
        .map(|(t, k, n)| Bar {
            label: t,
            rate: if *n == 0 { 0.0 } else { *k as f64 / *n as f64 },
            interval: wilson_interval(*k, *n),
        })
        .collect();
    let chart_img = render_bars(&format!("{name}: success per task (95% Wilson)"), &bar_refs)?;
    let chart = page_dir.join(CHART_FILE);
    crate::util::fs::write_atomic(&chart, &crate::video::png_bytes(&chart_img)?)?;

    let mut missing = Vec::new();
    let (mut episodes, mut videos) = (0, 0);
    let mut body = String::new();
    for (task, r) in &results.tasks {
        let _ = write!(body, "<h2>{}</h2><div class=episodes>", esc(task));
        for ep in &r.episode_results {
            episodes += 1;
            let exec = executed_video(dir, task, ep);
            let imag = ep.imagined.as_ref().map(|p| dir.join(p));
            let obs = ep.observation.as_ref().map(|p| dir.join(p));
            videos += exec.iter().chain(&imag).filter(|p| p.is_file()).count();
            let outcome = if ep.success { "success" } else { "fail" };
            let _ = write!(
                body,
                "<section class=\"episode {outcome}\"><h3>placement {} · {outcome}{}</h3>",
                ep.placement,
                ep.steps
                    .map(|s| format!(" · {s} steps"))
                    .unwrap_or_default()
            );
            if let Some(i) = &ep.instruction {
                let _ = write!(body, "<p class=instr>“{}”</p>", esc(i));
            }
            body.push_str("<div class=row>");
            body.push_str(&media("observation", &page_dir, obs.as_ref(), &mut missing));
            body.push_str(&media("imagined", &page_dir, imag.as_ref(), &mut missing));
            body.push_str(&media("executed", &page_dir, exec.as_ref(), &mut missing));
            body.push_str("</div><p class=figures>");
            let fig = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
            let _ = write!(
                body,
                "motion similarity {} · confidence {}",
                fig(ep.motion_similarity),
                fig(ep.confidence)
            );
            body.push_str("</p></section>");
        }
        body.push_str("</div>");
    }
    let latency = results
        .latency_ms
        .as_ref()
        .map(|l| {
            format!(
                "<p>latency per request: median {:.0} ms, p90 {:.0} ms</p>",
                l.median, l.p90
            )
        })
        .unwrap_or_default();
    let html = format!(
        "<!doctype html><html lang=en><head><meta charset=utf-8>\
         <title>videovla evaluation: {title}</title><style>{CSS}</style></head><body>\
         <h1>Closed-loop evaluation: {title}</h1>{table}{latency}\
         <img class=chart src=\"{chart_src}\" alt=\"success per task\">{body}\
         <script>{SCRIPT}</script></body></html>\n",
        title = esc(&name),
        table = success_table(&cols),
        chart_src = esc(&relative(&page_dir, &chart)),
    );
    crate::util::fs::write_atomic(page, html.as_bytes())?;
    Ok(ReportSummary {
        page: page.to_path_buf(),
        chart,
        episodes,
        videos,
        missing,
    })
}

const CSS: &str = "body{font-family:sans-serif;margin:1.5em;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 10px;text-align:left}\
tr.total{font-weight:bold;background:#f4f4f4}.ci{color:#777;font-size:90%}\
.chart{max-width:720px;display:block}.episodes{display:flex;flex-wrap:wrap;gap:12px}\
.episode{border:2px solid #ccc;border-radius:6px;padding:6px 10px}.episode.success{border-color:#2ca02c}\
.episode.fail{border-color:#d62728}.row{display:flex;gap:8px}figure{margin:0}\
figure img,figure video{width:192px;height:192px;object-fit:contain;background:#000;image-rendering:pixelated}\
.media.none{width:192px;height:192px;display:flex;align-items:center;justify-content:center;background:#eee;color:#777}\
h3{margin:4px 0;font-size:100%}.instr{margin:2px 0;font-style:italic}";

/// Marks each video's caption with whether the browser could load it.
const SCRIPT: &str = "document.querySelectorAll('video').forEach(function(v){\
var s=v.parentNode.querySelector('.status');\
function set(t){s.textContent=t;v.dataset.state=t;}\
if(v.readyState>=2){set('ready');}\
v.addEventListener('loadeddata',function(){set('ready');});\
v.addEventListener('error',function(){set('failed to load');});});";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_the_textbook_values() {
        // Wilson (1927) 95% bounds for 0/10 and 10/10: [0, 0.2775] and [0.7225, 1].
        let (lo, hi) = wilson_interval(0, 10);
        assert!(lo.abs() < 1e-12 && (hi - 0.2775).abs() < 1e-4, "{lo} {hi}");
        let (lo, hi) = wilson_interval(10, 10);
        assert!(
            (lo - 0.7225).abs() < 1e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(5, 10);
        assert!((lo + hi - 1.0).abs() < 1e-12, "symmetric about 1/2");
        assert!((lo - 0.2366).abs() < 1e-4, "{lo}");
    }

    #[test]
    fn relative_paths_climb_out_of_the_page_directory() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("eval/videos")).unwrap();
        std::fs::create_dir_all(d.path().join("site")).unwrap();
        let v = d.path().join("eval/videos/a.mp4");
        assert_eq!(relative(&d.path().join("eval"), &v), "videos/a.mp4");
        assert_eq!(relative(&d.path().join("site"), &v), "../eval/videos/a.mp4");
    }

    #[test]
    fn text_is_escaped() {
        assert_eq!(
            esc("<b>\"x\" & 'y'\u{1b}[31m"),
            "&lt;b&gt;&quot;x&quot; &amp; &#39;y&#39;[31m"
        );
    }
}
