//! `videovla report`: the evaluation page links every episode's media by a path that exists,
//! shows the success table with Wilson intervals and baselines, and renders in headless Chromium
//! with its videos loaded (Chromium from Debian's package, which .ci/run installs; under `CI` a
//! missing browser is a failure).

use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};
use std::process::Command;

fn frames(n: usize, shift: u8) -> Vec<RgbImage> {
    (0..n)
        .map(|t| {
            RgbImage::from_fn(64, 64, |x, y| {
                let on = (x as usize + 4 * t) % 32 < 16;
                Rgb([if on { 220 } else { 30 }, (y * 3) as u8, shift])
            })
        })
        .collect()
}

/// An evaluation directory as the Meta-World script writes it: results.json, videos/,
/// imagined/ and observations/.
fn eval_dir(root: &Path, policy: &str, successes: &[bool]) -> PathBuf {
    let dir = root.join(policy);
    for sub in ["videos", "imagined", "observations"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let mut eps = Vec::new();
    for (e, ok) in successes.iter().enumerate() {
        let outcome = if *ok { "success" } else { "fail" };
        let video = format!("videos/reach-v3_ep{e:02}_{outcome}.mp4");
        videovla::video::write_mp4(&dir.join(&video), &frames(12, 0), 10.0).unwrap();
        let imagined = format!("imagined/reach-v3_ep{e:02}.mp4");
        videovla::video::write_mp4(&dir.join(&imagined), &frames(9, 90), 8.0).unwrap();
        let obs = format!("observations/reach-v3_ep{e:02}.png");
        frames(1, 0)[0].save(dir.join(&obs)).unwrap();
        eps.push(serde_json::json!({
            "placement": e, "success": ok, "steps": 40 + e, "instruction": "reach the <goal>",
            "video": video, "imagined": imagined, "observation": obs,
            "motion_similarity": 0.5, "confidence": 0.25,
        }));
    }
    let k = successes.iter().filter(|s| **s).count();
    let results = serde_json::json!({
        "policy": policy,
        "tasks": {"reach-v3": {"episodes": successes.len(), "successes": k,
                                "success_rate": k as f64 / successes.len() as f64,
                                "episode_results": eps}},
        "latency_ms": {"median": 812.0, "p90": 900.0},
    });
    std::fs::write(dir.join("results.json"), results.to_string()).unwrap();
    dir
}

fn report(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_videovla"))
        .arg("report")
        .args(args)
        .output()
        .unwrap()
}

fn srcs(html: &str) -> Vec<String> {
    html.split("src=\"")
        .skip(1)
        .map(|s| s[..s.find('"').unwrap()].to_string())
        .collect()
}

#[test]
fn page_links_existing_media_and_tables_intervals() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = eval_dir(tmp.path(), "videovla", &[true, false, true, true]);
    let expert = eval_dir(tmp.path(), "expert", &[true; 4]);
    let site = tmp.path().join("site");
    let page = site.join("index.html");
    let out = report(&[
        dir.to_str().unwrap(),
        "-o",
        page.to_str().unwrap(),
        "--baseline",
        &format!("expert={}", expert.display()),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let html = std::fs::read_to_string(&page).unwrap();
    let links = srcs(&html);
    // chart + 4 episodes x (observation, imagined, executed)
    assert_eq!(links.len(), 13, "{links:?}");
    for l in &links {
        assert!(site.join(l).is_file(), "broken link {l}");
    }
    // 3/4 -> 75% [30%, 95%]; the expert's 4/4 -> 100% [51%, 100%] (Wilson 95%).
    assert!(
        html.contains("3 / 4</td><td><b>75%</b> <span class=ci>[30%, 95%]"),
        "{html}"
    );
    assert!(html.contains("4 / 4</td><td><b>100%</b> <span class=ci>[51%, 100%]"));
    assert!(
        html.contains("reach the &lt;goal&gt;"),
        "instructions are escaped"
    );
    assert!(site.join("success.png").is_file());
}

#[test]
fn bad_inputs_are_refused_with_what_was_found() {
    let tmp = tempfile::tempdir().unwrap();
    let out = report(&[tmp.path().to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("results.json"));
    std::fs::write(tmp.path().join("results.json"), "{\"episodes\": 3}").unwrap();
    let out = report(&[tmp.path().to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("tasks"), "{err}");
    let out = report(&[tmp.path().to_str().unwrap(), "--baseline", "expert"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("NAME=DIR"));
}

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|b| {
            std::env::var_os("PATH").and_then(|p| {
                std::env::split_paths(&p)
                    .map(|d| d.join(b))
                    .find(|c| c.is_file())
            })
        })
}

#[test]
fn page_renders_in_headless_chromium_with_videos_loaded() {
    let Some(browser) = chromium() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "chromium is required under CI (.ci/run installs Debian's package)"
        );
        eprintln!("skipped: no chromium on PATH (apt-get install chromium)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = eval_dir(tmp.path(), "videovla", &[true, false]);
    let out = report(&[dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let url = format!("file://{}", dir.join("report.html").display());
    let chrome = |extra: &[&str]| {
        let profile = tmp.path().join("profile");
        Command::new(&browser)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--mute-audio",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .args([
                "--autoplay-policy=no-user-gesture-required",
                "--window-size=1280,1000",
            ])
            .args(extra)
            .arg(&url)
            .output()
            .unwrap()
    };
    let shot = tmp.path().join("shot.png");
    let out = chrome(&[&format!("--screenshot={}", shot.display())]);
    assert!(
        shot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&shot).unwrap().to_rgb8();
    let non_white = img
        .pixels()
        .filter(|p| p.0.iter().any(|c| *c < 200))
        .count();
    let frac = non_white as f64 / (img.width() * img.height()) as f64;
    assert!(
        frac > 0.05,
        "the page looks blank ({:.1}% non-white)",
        100.0 * frac
    );
    let out = chrome(&["--dump-dom", "--virtual-time-budget=8000"]);
    let dom = String::from_utf8_lossy(&out.stdout);
    let ready = dom.matches("data-state=\"ready\"").count();
    assert_eq!(
        ready,
        4,
        "2 episodes x (imagined, executed) videos should load; DOM statuses: {:?}",
        dom.matches("class=\"status\">").count()
    );
}
