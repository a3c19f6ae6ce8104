//! `ecovla report` and `ecovla run --report` on the built-in demo: the page parses as HTML,
//! every chart section holds one SVG, and the marks in it are the run's — one trigger marker
//! per trigger in the JSON, one pattern-map column per update in the dump, one outlined bar
//! per dense step, one speedup point per benchmark row — and a real browser draws it.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use scraper::{ElementRef, Html, Selector};

use common::{ecovla, fails, ok, repo};

fn sel(s: &str) -> Selector {
    Selector::parse(s).unwrap()
}

/// The demo over the synthetic episode's first `steps` frames: run JSON, pruning dump and
/// the report `run --report` wrote.
struct DemoRun {
    dir: tempfile::TempDir,
    json: PathBuf,
    dump: PathBuf,
    report: PathBuf,
}

fn demo_run(steps: usize) -> DemoRun {
    let dir = tempfile::tempdir().unwrap();
    let (json, dump, report) = (
        dir.path().join("run.json"),
        dir.path().join("dump.safetensors"),
        dir.path().join("report.html"),
    );
    let stdout = ok(ecovla()
        .args(["run", "--config"])
        .arg(repo().join("configs/openvla-oft-demo.toml"))
        .args(["--steps", &steps.to_string(), "--json"])
        .arg(&json)
        .arg("--dump-pruning")
        .arg(&dump)
        .arg("--report")
        .arg(&report));
    assert!(stdout.contains("report: "), "{stdout}");
    DemoRun {
        dir,
        json,
        dump,
        report,
    }
}

fn parse(path: &Path) -> Html {
    let html = Html::parse_document(&std::fs::read_to_string(path).unwrap());
    assert!(
        html.errors.is_empty(),
        "HTML parse errors: {:?}",
        html.errors
    );
    html
}

/// The chart section `id`, asserting it holds exactly one SVG.
fn chart<'a>(html: &'a Html, id: &str) -> ElementRef<'a> {
    let section = html
        .select(&sel(&format!("section.chart#{id}")))
        .next()
        .unwrap_or_else(|| panic!("no chart section #{id}"));
    assert_eq!(
        section.select(&sel("svg")).count(),
        1,
        "#{id} holds one SVG"
    );
    section
}

fn filled<'a>(section: ElementRef<'a>, element: &str, fill: &str) -> Vec<ElementRef<'a>> {
    section
        .select(&sel(element))
        .filter(|e| e.attr("fill").is_some_and(|f| f.eq_ignore_ascii_case(fill)))
        .collect()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_demo_report_shows_the_runs_triggers_patterns_and_dense_steps() {
    let run = demo_run(64);
    let record = json(&run.json);
    let triggers: Vec<u64> = record["steps"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["triggered"] == true)
        .map(|s| s["step"].as_u64().unwrap())
        .collect();
    assert!(
        triggers.len() >= 2,
        "the demo triggers more than once: {triggers:?}"
    );
    assert_eq!(record["episode_phases"].as_array().unwrap().len(), 4);
    assert_eq!(record["config"]["pruning"]["method"], "eap");

    let html = parse(&run.report);
    let ids: Vec<&str> = html
        .select(&sel("section.chart"))
        .map(|s| s.attr("id").unwrap())
        .collect();
    assert_eq!(ids, ["triggers", "latency", "patterns", "overlap"]);

    // One trigger marker (a circle in the trigger colour) per trigger in the JSON.
    let markers = filled(chart(&html, "triggers"), "circle", "#D55E00");
    assert_eq!(markers.len(), triggers.len());

    // One outlined bar per dense step, and the legend's sample of one.
    let dense = record["steps"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["mode"] == "dense")
        .count();
    let outlines = chart(&html, "latency")
        .select(&sel("rect"))
        .filter(|r| r.attr("fill") == Some("none") && r.attr("stroke") == Some("#000000"))
        .count();
    assert_eq!(outlines, dense + 1);

    // One column of kept cells per update, in every panel (the panels share their x
    // mapping), and one panel per pruned block.
    let maps = chart(&html, "patterns");
    let kept = filled(maps, "rect", "#0072B2");
    let columns: BTreeSet<&str> = kept.iter().map(|r| r.attr("x").unwrap()).collect();
    assert_eq!(columns.len(), triggers.len());
    let blocks = record["model"]["prunable_blocks"].as_u64().unwrap() as usize;
    let panel_tops: BTreeSet<i64> = maps
        .select(&sel("text"))
        .filter(|t| t.text().any(|s| s.contains(" kept at the last update")))
        .map(|t| t.attr("y").unwrap().parse::<f64>().unwrap() as i64)
        .collect();
    assert_eq!(panel_tops.len(), blocks);

    // Overlap: one cell per block and update after the first.
    let cells = chart(&html, "overlap")
        .select(&sel("rect"))
        .filter(|r| {
            r.attr("fill")
                .is_some_and(|f| f != "#FFFFFF" && f != "none")
        })
        .count();
    // …plus the colour bar's 50 steps.
    assert_eq!(cells, blocks * (triggers.len() - 1) + 50);

    // The model and the config are tables.
    let setup: String = html
        .select(&sel("section#setup"))
        .next()
        .unwrap()
        .text()
        .collect();
    assert!(
        setup.contains("intermediate") && setup.contains("pruning.ratio"),
        "{setup}"
    );

    // `ecovla report` on the files the run wrote makes the same page.
    let again = run.dir.path().join("again.html");
    ok(ecovla()
        .arg("report")
        .arg(&run.json)
        .arg("--dump")
        .arg(&run.dump)
        .arg("--out")
        .arg(&again));
    assert_eq!(
        std::fs::read_to_string(&again).unwrap(),
        std::fs::read_to_string(&run.report).unwrap()
    );
}

#[test]
fn a_bench_adds_one_speedup_point_per_row() {
    let run = demo_run(6);
    let bench = run.dir.path().join("bench.json");
    ok(ecovla()
        .args(["bench", "--config"])
        .arg(repo().join("configs/openvla-oft-demo.toml"))
        .args(["--methods", "wanda,eap", "--ratios", "0.25,0.4"])
        .args([
            "--orchestrations",
            "interleaved",
            "--steps",
            "4",
            "--rounds",
            "2",
        ])
        .arg("--json")
        .arg(&bench));
    let rows = json(&bench)["results"].as_array().unwrap().clone();
    let points = rows
        .iter()
        .filter(|r| r["speedup_sparse"].is_number() && r["flops_ratio"].is_number())
        .count();
    assert_eq!(points, 4, "{rows:?}");
    let out = run.dir.path().join("with-bench.html");
    ok(ecovla()
        .arg("report")
        .arg(&run.json)
        .arg("--bench")
        .arg(&bench)
        .arg("--out")
        .arg(&out));
    let html = parse(&out);
    let speedup = chart(&html, "speedup");
    assert_eq!(speedup.select(&sel("circle")).count(), points);
    // Without --dump the pattern sections say how to get them.
    let maps = html.select(&sel("section#patterns")).next().unwrap();
    assert_eq!(maps.select(&sel("svg")).count(), 0);
    assert!(maps.text().collect::<String>().contains("--dump-pruning"));
}

#[test]
fn bad_report_inputs_are_errors_naming_the_file() {
    let run = demo_run(12);
    let out = run.dir.path().join("r.html");
    let report = |args: &[&Path]| {
        let mut cmd = ecovla();
        cmd.arg("report").arg(args[0]);
        for pair in args[1..].chunks(2) {
            cmd.arg(pair[0]).arg(pair[1]);
        }
        fails(cmd.arg("--out").arg(&out))
    };
    let err = report(&[Path::new("/nonexistent/run.json")]);
    assert!(err.contains("/nonexistent/run.json"), "{err}");
    let err = report(&[&run.dump]);
    assert!(
        err.contains("dump.safetensors") && err.contains("run record"),
        "{err}"
    );
    let err = report(&[&run.json, Path::new("--dump"), &run.json]);
    assert!(
        err.contains("run.json") && err.contains("pruning dump"),
        "{err}"
    );
    let err = report(&[&run.json, Path::new("--bench"), &run.json]);
    assert!(err.contains("benchmark record"), "{err}");

    // A dump from another run: updates at steps this run did not trigger.
    let mut other = json(&run.json);
    for s in other["steps"].as_array_mut().unwrap().iter_mut().skip(1) {
        s["triggered"] = false.into();
    }
    let other_json = run.dir.path().join("other.json");
    std::fs::write(&other_json, other.to_string()).unwrap();
    if json(&run.json)["summary"]["triggers"].as_u64().unwrap() > 1 {
        let err = report(&[&other_json, Path::new("--dump"), &run.dump]);
        assert!(
            err.contains("did not trigger") && err.contains("other.json"),
            "{err}"
        );
    }
    assert!(!out.exists(), "no report is written on an error");
}

/// Chromium from `ECOVLA_CHROMIUM`, else `/usr/bin/chromium`.
fn chromium() -> Option<PathBuf> {
    let path = std::env::var_os("ECOVLA_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    path.exists().then_some(path)
}

#[test]
fn headless_chromium_draws_the_demo_report() {
    let Some(browser) = chromium() else {
        assert!(
            std::env::var_os("ECOVLA_REQUIRE_BROWSER").is_none(),
            "ECOVLA_REQUIRE_BROWSER is set but there is no Chromium (install Debian's \
             `chromium` or set ECOVLA_CHROMIUM)"
        );
        eprintln!("skipped: no Chromium at /usr/bin/chromium or ECOVLA_CHROMIUM");
        return;
    };
    let run = demo_run(64);
    let shot = run.dir.path().join("shot.png");
    let profile = run.dir.path().join("profile");
    let log = run.dir.path().join("chromium.log");
    let mut child = Command::new(&browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--hide-scrollbars",
            "--window-size=1000,2600",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", run.report.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("starting chromium");
    // A browser that hangs fails the test instead of the whole CI run.
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > std::time::Duration::from_secs(120) {
            child.kill().unwrap();
            panic!("chromium took over 120 s to screenshot the report");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    let stderr = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        status.success() && shot.exists(),
        "chromium failed ({status}): {stderr}"
    );
    let img = image::open(&shot).unwrap().to_rgb8();
    let total = (img.width() * img.height()) as usize;
    let near = |p: &image::Rgb<u8>, c: [u8; 3]| {
        p.0.iter()
            .zip(c)
            .all(|(&a, b)| (a as i32 - b as i32).abs() <= 12)
    };
    let count = |c: [u8; 3]| img.pixels().filter(|p| near(p, c)).count();
    let not_white = img
        .pixels()
        .filter(|p| p.0.iter().any(|&v| v < 235))
        .count();
    // An error page or a blank one is almost all white or grey; the report is not.
    assert!(
        not_white * 100 > total * 5,
        "the page looks blank: {not_white} of {total} pixels are not white"
    );
    // The trigger markers, the backbone bars and the kept cells were drawn (each colour is
    // used by that mark alone; the thresholds are far below what the demo draws and far
    // above a legend's sample).
    for (what, colour, at_least) in [
        ("trigger markers", [0xD5, 0x5E, 0x00], 500),
        ("LLM backbone bars", [0xE6, 0x9F, 0x00], 20_000),
        ("kept cells", [0x00, 0x72, 0xB2], 20_000),
    ] {
        let n = count(colour);
        assert!(n > at_least, "{what}: {n} pixels in the screenshot");
    }
}
