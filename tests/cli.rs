//! The `emcal` binary's command-line face: help, usage errors (exit 2),
//! failures naming the file and line (exit 1), streaming `correct`, and
//! simulate -> fit -> correct -> evaluate end to end on pattern C.

use crate::common::{emcal, fit_sweeps, p, stderr};
use std::path::Path;

#[test]
fn help_works_on_every_file_subcommand() {
    let o = emcal(&["--help"]);
    assert_eq!(o.status.code(), Some(0));
    let text = String::from_utf8_lossy(&o.stdout);
    for sub in ["simulate", "latency", "fit", "correct", "evaluate"] {
        assert!(text.contains(sub), "top-level help lacks {sub}");
    }
    let cases: &[(&str, &[&str])] = &[
        (
            "simulate",
            &[
                "--pattern",
                "--speed",
                "--seed",
                "--out",
                "--latency-ms",
                "--drift-ppm",
            ],
        ),
        ("latency", &["--setup", "--recording"]),
        (
            "fit",
            &[
                "--setup",
                "--recording",
                "--latency-recording",
                "--latency-ms",
                "--max-degree",
                "--volume-centre",
                "--volume-size",
                "--out",
                "--report",
            ],
        ),
        ("correct", &["--model", "--in", "--out"]),
        ("evaluate", &["--model", "--truth"]),
    ];
    for (sub, flags) in cases {
        let o = emcal(&[sub, "--help"]);
        assert_eq!(o.status.code(), Some(0), "{sub} --help");
        let text = String::from_utf8_lossy(&o.stdout);
        for f in *flags {
            assert!(text.contains(f), "{sub} --help lacks {f}:\n{text}");
        }
    }
}

#[test]
fn bad_arguments_exit_with_2() {
    let cases: &[&[&str]] = &[
        &["simulate", "--pattern", "Z", "--out", "x"],
        &["simulate", "--pattern", "C"],
        &[
            "fit",
            "--setup",
            "s.json",
            "--recording",
            "v.csv",
            "--out",
            "m.json",
            "--max-degree",
            "x",
        ],
        &[
            "fit",
            "--setup",
            "s.json",
            "--recording",
            "v.csv",
            "--out",
            "m.json",
            "--max-degree",
            "99",
        ],
        &["fit", "--setup", "s.json", "--out", "m.json"],
        &[
            "fit",
            "--setup",
            "s.json",
            "--recording",
            "v.csv",
            "--out",
            "m.json",
            "--latency-ms",
            "28",
            "--latency-recording",
            "l.csv",
        ],
        &[
            "fit",
            "--setup",
            "s.json",
            "--recording",
            "v.csv",
            "--out",
            "m.json",
            "--volume-size",
            "1,2",
        ],
        &[
            "fit",
            "--setup",
            "s.json",
            "--recording",
            "v.csv",
            "--out",
            "m.json",
            "--volume-size",
            "1,-2,3",
        ],
        &["correct", "--model", "m.json"],
        &["evaluate", "--truth", "dir"],
        &["latency", "--setup", "s.json", "--recording", "r.csv", "--bogus"],
    ];
    for args in cases {
        let o = emcal(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).is_empty());
    }
}

#[test]
fn missing_and_malformed_files_exit_with_1_naming_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-setup.json");
    let v = dir.path().join("V.csv");
    let out = dir.path().join("model.json");
    std::fs::write(&v, "device,tool,t,valid,x,y,z,qw,qx,qy,qz\n").unwrap();
    let o = emcal(&[
        "fit",
        "--setup",
        p(&missing),
        "--recording",
        p(&v),
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains(p(&missing)), "{}", stderr(&o));
    assert!(!out.exists());

    // a good setup, a recording broken on line 3
    let setup = dir.path().join("setup.json");
    emcal::io::setup::write_setup(
        &setup,
        &emcal::core::hybrid::Setup {
            transmitter_in_generator_marker: emcal::core::pose::Pose::identity(),
            receiver_in_stylus_marker: emcal::core::pose::Pose::identity(),
        },
    )
    .unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        "device,tool,t,valid,x,y,z,qw,qx,qy,qz\nmagnetic,receiver,0,1,0,0,0,1,0,0,0\nmagnetic,receiver,0.1,1,0,0\n",
    )
    .unwrap();
    for args in [
        vec!["latency", "--setup", p(&setup), "--recording", p(&bad)],
        vec![
            "fit",
            "--setup",
            p(&setup),
            "--recording",
            p(&v),
            "--recording",
            p(&bad),
            "--out",
            p(&out),
        ],
    ] {
        let o = emcal(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let want = format!("{}:3:", p(&bad));
        assert!(stderr(&o).contains(&want), "{args:?}: {}", stderr(&o));
    }
    // a well-formed recording without optical data: the fit names file and tools
    let only_em = dir.path().join("only_em.csv");
    std::fs::write(
        &only_em,
        "device,tool,t,valid,x,y,z,qw,qx,qy,qz\nmagnetic,receiver,0,1,0,0,0,1,0,0,0\noptical,stylus,0,0,0,0,0,0,0,0,0\n",
    )
    .unwrap();
    for args in [
        vec!["latency", "--setup", p(&setup), "--recording", p(&only_em)],
        vec![
            "fit",
            "--setup",
            p(&setup),
            "--recording",
            p(&only_em),
            "--out",
            p(&out),
        ],
    ] {
        let o = emcal(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let e = stderr(&o);
        assert!(
            e.contains(p(&only_em)) && e.contains("generator, stylus"),
            "{args:?}: {e}"
        );
        assert!(!e.contains("receiver,"), "{e}");
    }
    assert!(!out.exists());
    // correct with a missing model; evaluate with a missing truth dir
    let poses = dir.path().join("poses.csv");
    std::fs::write(&poses, "t,valid,x,y,z,qw,qx,qy,qz\n").unwrap();
    let corrected = dir.path().join("corrected.csv");
    let o = emcal(&[
        "correct",
        "--model",
        p(&out),
        "--in",
        p(&poses),
        "--out",
        p(&corrected),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains(p(&out)), "{}", stderr(&o));
    assert!(!corrected.exists());
    let o = emcal(&["evaluate", "--model", p(&out), "--truth", p(dir.path())]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("model.json"), "{}", stderr(&o));
}

#[test]
fn correct_passes_invalid_rows_through_and_stops_at_a_bad_line_without_output() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.json");
    crate::common::write_constant_model(&model, [0.0; 3], [1.0, 2.0, 3.0], [0.0; 3]);
    let poses = dir.path().join("poses.csv");
    std::fs::write(
        &poses,
        "# EM readings\nt,valid,x,y,z,qw,qx,qy,qz\n0.0,0,NaN,NaN,NaN,NaN,NaN,NaN,NaN\n0.1,0,5,6,7,1,0,0,0\n",
    )
    .unwrap();
    let out = dir.path().join("corrected.csv");
    let o = emcal(&[
        "correct",
        "--model",
        p(&model),
        "--in",
        p(&poses),
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let rows = emcal::io::pose_csv::read_poses(&out).unwrap();
    assert_eq!(rows.len(), 2);
    assert!(rows.iter().all(|r| !r.valid && r.inside == Some(false)));
    // the invalid row's numbers are kept as they were, uncorrected
    assert_eq!(
        rows[1].receiver_in_transmitter.translation.vector.as_slice(),
        &[5.0, 6.0, 7.0]
    );
    assert_eq!(rows[0].t_s, 0.0);
    // a malformed row: exit 1 naming file:line, the old output untouched
    let before = std::fs::read(&out).unwrap();
    std::fs::write(
        &poses,
        "t,valid,x,y,z,qw,qx,qy,qz\n0.0,0,0,0,0,1,0,0,0\n\n0.2,0,1,2\n",
    )
    .unwrap();
    let o = emcal(&[
        "correct",
        "--model",
        p(&model),
        "--in",
        p(&poses),
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains(&format!("{}:4:", p(&poses))),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(&out).unwrap(), before);
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        3,
        "no temp file left behind"
    );
}

fn mean_position_error(a: &[emcal::io::pose_csv::PoseRow], b: &[emcal::io::pose_csv::PoseRow]) -> f64 {
    assert_eq!(a.len(), b.len());
    let e: Vec<f64> = a
        .iter()
        .zip(b)
        .map(|(x, y)| {
            (x.receiver_in_transmitter.translation.vector - y.receiver_in_transmitter.translation.vector)
                .norm()
        })
        .collect();
    e.iter().sum::<f64>() / e.len() as f64
}

/// simulate -> latency -> fit -> correct -> evaluate on pattern C at 40 mm/s
/// (the paper's set-up); checks every step and returns the grid's mean
/// position error (mm) before and after correction, computed here from the
/// files `correct` wrote and the simulator's truth.
/// What one run of the pattern C pipeline gave (the worked example of
/// `docs/FORMATS.md` quotes these).
struct Pipeline {
    /// Mean grid position error before / after correction (mm).
    before_mm: f64,
    after_mm: f64,
    /// EM samples of the two sweeps, and nodes of the truth grid.
    sweep_samples: [usize; 2],
    grid_nodes: usize,
    /// `emcal latency` on the metal-free recording: (ms, sigma ms).
    metal_free_ms: (f64, f64),
    /// `report.json` of `emcal fit`, and what `emcal evaluate` printed.
    report: emcal::io::model::ReportFile,
    evaluation: serde_json::Value,
}

/// The pipeline runs once for all the tests that look at it.
fn pattern_c_pipeline() -> &'static Pipeline {
    static PIPELINE: std::sync::OnceLock<Pipeline> = std::sync::OnceLock::new();
    PIPELINE.get_or_init(run_pattern_c_pipeline)
}

fn run_pattern_c_pipeline() -> Pipeline {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("session");
    let o = emcal(&[
        "simulate",
        "--pattern",
        "C",
        "--speed",
        "40",
        "--seed",
        "1",
        "--out",
        p(&s),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for f in [
        "V.csv",
        "W.csv",
        "latency_metal_free.csv",
        "latency_in_place.csv",
        "setup.json",
        "truth/grid_measured.csv",
        "truth/grid_true.csv",
    ] {
        assert!(s.join(f).is_file(), "simulate did not write {f}");
    }
    // the recordings read back and hold all three tools
    let v = emcal::io::recording::read_recording(&s.join("V.csv")).unwrap();
    for tool in [
        emcal::core::sample::Tool::Receiver,
        emcal::core::sample::Tool::Generator,
        emcal::core::sample::Tool::Stylus,
    ] {
        assert!(v.count(tool).1 > 100, "{tool:?}");
    }
    // latency from the metal-free recording: 28 ms within 0.5 ms (issue 2)
    let o = emcal(&[
        "latency",
        "--setup",
        p(&s.join("setup.json")),
        "--recording",
        p(&s.join("latency_metal_free.csv")),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let lat: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let ms = lat["latency_ms"].as_f64().unwrap();
    assert!((ms - 28.0).abs() < 0.5, "latency {ms} ms");
    let metal_free_ms = (ms, lat["sigma_ms"].as_f64().unwrap());

    let model = dir.path().join("model.json");
    let report = dir.path().join("report.json");
    let o = fit_sweeps(
        &s.join("setup.json"),
        &s,
        &[
            "--latency-recording",
            p(&s.join("latency_in_place.csv")),
            "--out",
            p(&model),
            "--report",
            p(&report),
        ],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("chosen: position"), "{}", stderr(&o));
    let r = emcal::io::model::read_report(&report).unwrap();
    assert_eq!(r.points.per_sweep.len(), 2);
    assert_eq!(
        emcal::io::model::load_model(&model).unwrap().report,
        r.to_fit_report()
    );

    // correct the grid and judge it against the truth, independently of `evaluate`
    let corrected = dir.path().join("corrected.csv");
    let o = emcal(&[
        "correct",
        "--model",
        p(&model),
        "--in",
        p(&s.join("truth/grid_measured.csv")),
        "--out",
        p(&corrected),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let measured = emcal::io::pose_csv::read_poses(&s.join("truth/grid_measured.csv")).unwrap();
    let truth = emcal::io::pose_csv::read_poses(&s.join("truth/grid_true.csv")).unwrap();
    let after_rows = emcal::io::pose_csv::read_poses(&corrected).unwrap();
    let before = mean_position_error(&measured, &truth);
    let after = mean_position_error(&after_rows, &truth);
    eprintln!(
        "grid: uncorrected mean {before:.2} mm, corrected {after:.3} mm ({:.1}x)",
        before / after
    );

    // evaluate agrees with what correct wrote
    let o = emcal(&["evaluate", "--model", p(&model), "--truth", p(&s.join("truth"))]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let e_after = e["position_mm"]["after"]["mean"].as_f64().unwrap();
    let e_before = e["position_mm"]["before"]["mean"].as_f64().unwrap();
    assert!(
        (e_after - after).abs() < 1e-9 && (e_before - before).abs() < 1e-9,
        "{e}"
    );
    assert!(e["inside_fraction"].as_f64().unwrap() > 0.0);
    let w = emcal::io::recording::read_recording(&s.join("W.csv")).unwrap();
    let receiver = emcal::core::sample::Tool::Receiver;
    Pipeline {
        before_mm: before,
        after_mm: after,
        sweep_samples: [v.count(receiver).0, w.count(receiver).0],
        grid_nodes: measured.len(),
        metal_free_ms,
        report: r,
        evaluation: e,
    }
}

#[test]
fn simulate_fit_correct_evaluate_pipeline_on_pattern_c() {
    let &Pipeline {
        before_mm: before,
        after_mm: after,
        ..
    } = pattern_c_pipeline();
    // the simulated distortion is in the paper's range, and the model helps
    assert!((15.0..=30.0).contains(&before), "uncorrected {before} mm");
    assert!(
        after < before,
        "correction made the grid worse: {before} -> {after} mm"
    );
}

/// Issue 2's acceptance numbers: at most 1.2 mm mean error on the truth
/// grid after correction, and at least 15 times better than uncorrected.
#[test]
fn pattern_c_meets_the_issue_accuracy_target() {
    let &Pipeline {
        before_mm: before,
        after_mm: after,
        ..
    } = pattern_c_pipeline();
    assert!(after <= 1.2, "corrected mean error {after} mm");
    assert!(before / after >= 15.0, "only {:.1}x better", before / after);
}

/// The results paragraph of the worked example in `docs/FORMATS.md`, as
/// this run of the pipeline words it (numbers to the precision quoted).
fn worked_example_lines(run: &Pipeline) -> Vec<String> {
    let (r, e) = (&run.report, &run.evaluation);
    let num = |v: &serde_json::Value| v.as_f64().unwrap();
    vec![
        format!(
            "- `simulate` wrote two sweeps of {} and {} EM samples and a {}-node truth grid;",
            run.sweep_samples[0], run.sweep_samples[1], run.grid_nodes
        ),
        format!(
            "- `latency` on the metal-free recording found {:.2} +/- {:.2} ms (true 28);",
            run.metal_free_ms.0, run.metal_free_ms.1
        ),
        format!(
            "- `fit` took {:.2} +/- {:.2} ms from the in-place recording, chose {} for position \
             and {} for orientation, estimated the accuracy at {:.2} mm and {:.2} deg, and found \
             {:.0}% of the target volume covered;",
            r.latency_ms,
            r.latency_sigma_ms,
            r.chosen_position.label(),
            r.chosen_orientation.label(),
            r.estimated_accuracy_mm,
            r.estimated_accuracy_deg,
            100.0 * r.coverage_fraction,
        ),
        format!(
            "- `evaluate` reported the grid's mean position error going from {:.2} mm to {:.2} mm \
             ({:.1}x; {:.2} mm over the {:.0}% of nodes inside the sampled region).",
            num(&e["position_mm"]["before"]["mean"]),
            num(&e["position_mm"]["after"]["mean"]),
            num(&e["improvement_factor"]),
            num(&e["position_mm"]["after_inside"]["mean"]),
            100.0 * num(&e["inside_fraction"]),
        ),
    ]
}

/// The worked example in `docs/FORMATS.md` quotes what the engine gives
/// today: its results block must equal what this run produces, so the
/// document cannot drift from the code. On a deliberate change of the
/// engine, paste the block this test prints.
#[test]
fn formats_worked_example_quotes_what_the_pipeline_gives() {
    let doc_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/FORMATS.md");
    let doc = std::fs::read_to_string(&doc_path).unwrap();
    let quoted: Vec<&str> = doc
        .lines()
        .skip_while(|l| !l.contains("worked-example-results: begin"))
        .skip(1)
        .take_while(|l| !l.contains("worked-example-results: end"))
        .collect();
    let produced = worked_example_lines(pattern_c_pipeline());
    assert_eq!(
        quoted,
        produced,
        "the worked example in {} no longer matches the engine; its results block should read:\n{}",
        doc_path.display(),
        produced.join("\n")
    );
}

#[test]
fn fit_on_a_rod_held_still_fails_plainly_with_poor_coverage() {
    // 5 s of a rod that never moves: plenty of pairs, no spread at all
    let dir = tempfile::tempdir().unwrap();
    let setup = dir.path().join("setup.json");
    emcal::io::setup::write_setup(
        &setup,
        &emcal::core::hybrid::Setup {
            transmitter_in_generator_marker: emcal::core::pose::Pose::identity(),
            receiver_in_stylus_marker: emcal::core::pose::Pose::identity(),
        },
    )
    .unwrap();
    let mut text = String::from("device,tool,t,valid,x,y,z,qw,qx,qy,qz\n");
    for k in 0..200 {
        let t = k as f64 * 0.025;
        text.push_str(&format!("magnetic,receiver,{t},1,10.5,20,200,1,0,0,0\n"));
        if k % 2 == 0 {
            text.push_str(&format!("optical,generator,{t},1,0,0,0,1,0,0,0\n"));
            text.push_str(&format!("optical,stylus,{t},1,10,20,201,1,0,0,0\n"));
        }
    }
    let v = dir.path().join("still.csv");
    std::fs::write(&v, text).unwrap();
    let model = dir.path().join("model.json");
    let o = emcal(&[
        "fit",
        "--setup",
        p(&setup),
        "--recording",
        p(&v),
        "--latency-ms",
        "0",
        "--out",
        p(&model),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("coverage too poor"), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"));
    assert!(!model.exists());
}

#[test]
fn fit_with_a_setup_that_carries_its_uncertainty_includes_it_in_the_estimate() {
    // the same sweeps fitted twice: with the set-up file `emcal simulate`
    // wrote, and with that file plus the standard errors a rig step would
    // add; the second estimate (and every pose's expected error) includes
    // the set-up's share and the report says so
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("session");
    let o = emcal(&["simulate", "--pattern", "D", "--seed", "4", "--out", p(&s)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let plain = s.join("setup.json");
    let with_sigma = s.join("setup_rig.json");
    let setup = emcal::io::setup::read_setup(&plain).unwrap();
    let u = emcal::core::hybrid::SetupUncertainty {
        transmitter_sigma_mm: 0.3,
        transmitter_sigma_deg: 0.2,
        receiver_sigma_mm: 0.3,
        receiver_sigma_deg: 0.2,
    };
    emcal::io::setup::write_setup_with(&with_sigma, &setup, Some(&u)).unwrap();
    let fit = |setup: &Path, name: &str| {
        let model = dir.path().join(format!("{name}.json"));
        let o = fit_sweeps(setup, &s, &["--latency-ms", "28", "--out", p(&model)]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let m = emcal::io::model::load_model(&model).unwrap();
        let p_mm = [0.0, 0.0, 200.0];
        (
            m.report.cv.estimated_accuracy_mm,
            m.model.region.setup_error_mm(),
            m.model
                .correct(&emcal::core::pose::Pose::from_parts(
                    nalgebra::Translation3::new(p_mm[0], p_mm[1], p_mm[2]),
                    nalgebra::UnitQuaternion::identity(),
                ))
                .expected_error_mm,
            stderr(&o),
        )
    };
    let (est0, share0, pose0, said0) = fit(&plain, "plain");
    let (est1, share1, pose1, said) = fit(&with_sigma, "sigma");
    assert_eq!(share0, 0.0);
    assert!((0.5..0.8).contains(&share1), "{share1}");
    assert!(
        (est1 * est1 - (est0 * est0 + share1 * share1)).abs() < 0.35 * est1 * est1,
        "{est0} {share1} {est1}"
    );
    // a pose is told the RMS: the mean in quadrature, times sqrt(3 pi / 8)
    let rms_share = emcal::core::coverage::RMS_OVER_MEAN_3D * share1;
    assert!(
        pose1 > pose0 && ((pose1 * pose1 - pose0 * pose0).sqrt() - rms_share).abs() < 1e-6,
        "{pose0} {pose1} {share1}"
    );
    assert!(said.contains("includes the set-up's own error"), "{said}");
    // without its standard errors the report says what the estimate leaves out
    assert!(said0.contains("leaves out the set-up's own error"), "{said0}");
    assert!(!said.contains("leaves out the set-up's own error"), "{said}");
}

/// `simulate --witness` puts a witness receiver's rows in the recordings,
/// and `fit` keeps their median and spread in the model's report (the
/// reference the stale-calibration alarm watches); without it, neither.
#[test]
fn a_simulated_witness_receiver_is_recorded_and_fit_keeps_its_reference() {
    use emcal::core::sample::Tool;
    let dir = tempfile::tempdir().unwrap();
    for witness in [true, false] {
        let s = dir.path().join(format!("session-{witness}"));
        let mut args = vec!["simulate", "--pattern", "D", "--seed", "2", "--out", p(&s)];
        if witness {
            args.push("--witness");
        }
        let o = emcal(&args);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let recs: Vec<_> = ["V.csv", "W.csv"]
            .iter()
            .map(|f| emcal::io::recording::read_recording(&s.join(f)).unwrap())
            .collect();
        let rows: usize = recs.iter().map(|r| r.count(Tool::Witness).1).sum();
        let receiver_rows: usize = recs.iter().map(|r| r.count(Tool::Receiver).0).sum();
        let model = s.join("model.json");
        let o = fit_sweeps(&s.join("setup.json"), &s, &["--out", p(&model)]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let file: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
        let w = &file["report"]["witness"];
        if !witness {
            assert_eq!(rows, 0);
            assert!(w.is_null(), "{w}");
            continue;
        }
        // one witness reading per EM frame
        assert_eq!(
            recs.iter().map(|r| r.count(Tool::Witness).0).sum::<usize>(),
            receiver_rows
        );
        assert_eq!(w["readings"].as_u64(), Some(rows as u64));
        // where the simulator put it (its reading bent by the field by a few mm)
        let placed = emcal::devices::sim::SimOptions::default().witness_beside_volume();
        let at: Vec<f64> = (0..3).map(|a| w["position_mm"][a].as_f64().unwrap()).collect();
        let off = (0..3).map(|a| (at[a] - placed[a]).powi(2)).sum::<f64>().sqrt();
        assert!(off < 30.0, "{at:?} vs {placed:?}");
        // its spread: the simulator's EM noise, 1.8 mm RMS
        let noise = w["noise_rms_mm"].as_f64().unwrap();
        assert!((noise - 1.8).abs() < 0.3, "{noise}");
    }
}
