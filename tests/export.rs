//! `emcal export-field` (the model as a displacement field 3D Slicer loads
//! as a transform, checked with SimpleITK as the peer) and `emcal fit
//! --pairs` (the fit from poses a reference already paired).

use crate::common::{emcal, p, stderr, write_constant_model, write_polynomial_model};
use emcal::core::hybrid::Pair;
use emcal::core::pose::Pose;
use emcal::devices::sim::{FieldKind, Rig, SimOptions};
use emcal::io::pose_csv::{PoseRow, write_poses};
use std::path::{Path, PathBuf};

/// The NRRD header's `key: value` fields and the data after the blank line.
fn read_nrrd(path: &Path) -> (Vec<(String, String)>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes.windows(2).position(|w| w == b"\n\n").unwrap() + 2;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    assert!(header.starts_with("NRRD0004\n"), "{header}");
    let fields = header
        .lines()
        .skip(1)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (k, v) = l.split_once(":=").or_else(|| l.split_once(": ")).unwrap();
            (k.to_string(), v.to_string())
        })
        .collect();
    let data = bytes[end..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (fields, data)
}

fn field<'a>(fields: &'a [(String, String)], key: &str) -> &'a str {
    &fields.iter().find(|(k, _)| k == key).unwrap().1
}

#[test]
fn a_constant_model_exports_its_hand_computed_lps_vector_on_a_hand_computed_grid() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.json");
    // e_p = (1, 2, 3) mm over 200 x 200 x 20 mm centred at (10, -20, 200)
    write_constant_model(&model, [10.0, -20.0, 200.0], [1.0, 2.0, 3.0], [0.0; 3]);
    let out = dir.path().join("f.nrrd");
    let o = emcal(&[
        "export-field",
        "--model",
        p(&model),
        "--out",
        p(&out),
        "--padding-mm",
        "10",
        "--spacing-mm",
        "5",
    ]);
    // (a constant field interpolates exactly)
    assert!(stderr(&o).contains("within 0.000 mm"), "{}", stderr(&o));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("orientation"), "{}", stderr(&o));
    let (fields, data) = read_nrrd(&out);
    // x -100..120 -> L -120..100; y -130..90 -> P -90..130; z 180..220
    assert_eq!(field(&fields, "space origin"), "(-120,-90,180)");
    // 220 / 5 + 1 = 45 nodes along L and P, 40 / 5 + 1 = 9 along S
    assert_eq!(field(&fields, "sizes"), "3 45 45 9");
    assert_eq!(field(&fields, "space"), "left-posterior-superior");
    assert_eq!(field(&fields, "type"), "float");
    assert_eq!(field(&fields, "endian"), "little");
    assert_eq!(field(&fields, "kinds"), "vector domain domain domain");
    assert_eq!(field(&fields, "intent_code"), "1006");
    assert_eq!(field(&fields, "displacement field type"), "modeling");
    assert_eq!(field(&fields, "measurement frame"), "(1,0,0) (0,1,0) (0,0,1)");
    assert_eq!(data.len(), 3 * 45 * 45 * 9);
    // the transmitter's (1, 2, 3) is LPS (-1, -2, 3) at every node
    for v in data.chunks_exact(3) {
        assert_eq!(v, [-1.0, -2.0, 3.0]);
    }
    // an existing file is kept unless --force
    let o = emcal(&["export-field", "--model", p(&model), "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    let o = emcal(&["export-field", "--model", p(&model), "--out", p(&out), "--force"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn export_field_refuses_unknown_formats_and_absurd_grids() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.json");
    write_constant_model(&model, [0.0, 0.0, 200.0], [1.0, 0.0, 0.0], [0.0; 3]);
    for name in ["f.hdf", "f.nii", "f"] {
        let out = dir.path().join(name);
        let o = emcal(&["export-field", "--model", p(&model), "--out", p(&out)]);
        assert_eq!(o.status.code(), Some(1), "{name}");
        let e = stderr(&o);
        assert!(
            e.contains(".nrrd") && e.contains(".mha") && e.contains(".h5"),
            "{name}: {e}"
        );
        assert!(!out.exists());
    }
    let out = dir.path().join("f.nrrd");
    for (flag, v, says) in [
        ("--spacing-mm", "0", "spacing"),
        ("--spacing-mm", "0.01", "nodes"),
        ("--padding-mm", "-1", "padding"),
    ] {
        let o = emcal(&["export-field", "--model", p(&model), "--out", p(&out), flag, v]);
        assert_eq!(o.status.code(), Some(1), "{flag} {v}");
        assert!(stderr(&o).contains(says), "{flag} {v}: {}", stderr(&o));
        assert!(!out.exists());
    }
}

/// An `.h5` file holds the inverse field; where the correction folds
/// space (two readings corrected to one place) there is none, and the
/// export is refused, saying where and why, unless `--allow-misses`.
#[test]
fn a_correction_that_folds_space_is_refused_as_h5_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.json");
    // c_x = -52.1 (x / 100)^3 mm: x - 52.1 x^3 / 1e6 turns back at |x| = 80 mm
    let k = 1e6 / (3.0 * 6400.0);
    write_polynomial_model(
        &model,
        [0.0, 0.0, 200.0],
        3,
        |e| if e == [3, 0, 0] { [-k, 0.0, 0.0] } else { [0.0; 3] },
        [0.0; 3],
    );
    let out = dir.path().join("f.h5");
    let o = emcal(&["export-field", "--model", p(&model), "--out", p(&out)]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(!out.exists());
    for says in [
        "folds space",
        "not unique",
        ".nrrd",
        "--allow-misses",
        "more than 0.5 mm",
    ] {
        assert!(e.contains(says), "{says}: {e}");
    }
    // the two readings named correct to one place (hand-computed map)
    let f = |x: f64| x - k * x.powi(3) / 1e6;
    let named: Vec<f64> = e
        .split("(e.g. (")
        .nth(1)
        .and_then(|r| r.split(" mm)").next())
        .unwrap()
        .split(['(', ')', ','])
        .filter_map(|v| v.trim().strip_prefix("and ").unwrap_or(v.trim()).parse().ok())
        .collect();
    assert_eq!(named.len(), 6, "{e}");
    assert!((f(named[0]) - f(named[3])).abs() < 0.2, "{named:?}");
    assert!((named[0] - named[3]).abs() > 10.0, "{named:?}");
    let o = emcal(&[
        "export-field",
        "--model",
        p(&model),
        "--out",
        p(&out),
        "--allow-misses",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("written anyway"), "{}", stderr(&o));
    assert!(out.exists());
    // .nrrd carries the correction itself, folds and all
    let o = emcal(&[
        "export-field",
        "--model",
        p(&model),
        "--out",
        p(&dir.path().join("f.nrrd")),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// What the SimpleITK peer reported, or None when it is missing (and not
/// required).
fn sitk_peer(field: &Path, measured: &Path, corrected: &Path) -> Option<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/sitk_field_peer.py");
    let required = std::env::var("EMCAL_REQUIRE_PEERS").is_ok_and(|v| v == "1");
    let out = match std::process::Command::new("python3")
        .arg(script)
        .args([field, measured, corrected])
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            assert!(!required, "EMCAL_REQUIRE_PEERS=1 but python3 cannot run: {e}");
            eprintln!("note: python3 not available; SimpleITK check skipped");
            return None;
        }
    };
    if out.status.code() == Some(3) {
        assert!(!required, "EMCAL_REQUIRE_PEERS=1 but SimpleITK is missing");
        eprintln!("note: SimpleITK not installed; check skipped");
        return None;
    }
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

/// The receiver rows of a recording as a pose CSV (measured EM poses).
fn receiver_poses(recording: &Path, out: &Path) {
    let rec = emcal::io::recording::read_recording(recording).unwrap();
    let s = rec.stream(emcal::core::sample::Tool::Receiver);
    let rows: Vec<PoseRow> = (0..s.len())
        .map(|i| PoseRow {
            t_s: s.t_s[i],
            valid: s.valid[i],
            receiver_in_transmitter: s.poses[i],
            inside: None,
            expected_error_mm: None,
        })
        .collect();
    write_poses(out, &rows, false).unwrap();
}

fn run_ok(args: &[&str]) {
    let o = emcal(args);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", stderr(&o));
}

/// A simulated pattern C session of `field` and `seed` in `dir/s`, its
/// model fitted (latency 28 ms) to `dir/model.json` and the sweep's
/// receiver poses in `dir/sweep.csv`; the session directory.
fn simulated_fit(dir: &Path, field: &str, seed: &str) -> PathBuf {
    let s = dir.join("s");
    let sp = |n: &str| s.join(n);
    run_ok(&[
        "simulate",
        "--pattern",
        "C",
        "--seed",
        seed,
        "--field",
        field,
        "--out",
        p(&s),
    ]);
    run_ok(&[
        "fit",
        "--setup",
        p(&sp("setup.json")),
        "--recording",
        p(&sp("V.csv")),
        "--recording",
        p(&sp("W.csv")),
        "--latency-ms",
        "28",
        "--out",
        p(&dir.join("model.json")),
    ]);
    receiver_poses(&sp("V.csv"), &dir.join("sweep.csv"));
    s
}

/// SimpleITK, reading the exported file as ITK does for Slicer, moves the
/// measured EM points of a sweep and of the truth grid where `emcal
/// correct` moves them, within 0.05 mm wherever the model interpolates;
/// for both fields, two seeds, NRRD and MetaImage.
#[test]
fn simpleitk_moves_measured_points_where_emcal_correct_does() {
    let mut worst: Vec<String> = vec![];
    for (field, seed) in [
        ("default", "1"),
        ("harder", "2"),
        ("default", "3"),
        ("harder", "4"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let s = simulated_fit(dir.path(), field, seed);
        let d = |n: &str| dir.path().join(n);
        let sp = |n: &str| s.join(n);
        let inputs = [sp("truth/grid_measured.csv"), d("sweep.csv")];
        let outputs = [d("grid_corrected.csv"), d("sweep_corrected.csv")];
        for (i, o) in inputs.iter().zip(&outputs) {
            run_ok(&[
                "correct",
                "--model",
                p(&d("model.json")),
                "--in",
                p(i),
                "--out",
                p(o),
            ]);
        }
        for ext in ["nrrd", "mha"] {
            let f = d(&format!("field.{ext}"));
            let o = emcal(&["export-field", "--model", p(&d("model.json")), "--out", p(&f)]);
            assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
            // the interpolation error export-field estimates and prints
            let said: f64 = stderr(&o)
                .split("interpolation within ")
                .nth(1)
                .and_then(|s| s.split(' ').next())
                .unwrap()
                .parse()
                .unwrap();
            for (i, o) in inputs.iter().zip(&outputs) {
                let Some(r) = sitk_peer(&f, i, o) else {
                    return;
                };
                assert_eq!(r["components"], 3, "{r}");
                assert_eq!(r["pixel_type"], "vector of 32-bit float", "{r}");
                assert_eq!(
                    r["direction"],
                    serde_json::json!([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
                );
                // the keys reach ITK's dictionary, where Slicer looks for them
                assert_eq!(r["displacement_field_type"], "modeling", "{r}");
                assert_eq!(r["intent_code"], "1006", "{r}");
                assert_eq!(r["outside_grid"], 0, "{r}");
                let n_in = r["inside"]["count"].as_u64().unwrap();
                let n_all = r["all"]["count"].as_u64().unwrap();
                assert!(n_in as f64 > 0.5 * n_all as f64, "{r}");
                let max_in = r["inside"]["max"].as_f64().unwrap();
                let line = format!(
                    "{field} seed {seed} {ext} {}: {n_in} inside, max {max_in:.4} mean {:.5} mm; all {n_all}: max {:.3} mm",
                    i.file_name().unwrap().to_string_lossy(),
                    r["inside"]["mean"].as_f64().unwrap(),
                    r["all"]["max"].as_f64().unwrap(),
                );
                eprintln!("{line} (estimated {said} mm)");
                assert!(max_in <= 0.05, "{line}");
                assert!(max_in <= 1.5 * said + 0.002, "{line}: estimated {said} mm");
                worst.push(line);
            }
        }
    }
    assert_eq!(worst.len(), 16);
}

/// SimpleITK reads the `.h5` file with ITK's transform reader as a
/// `DisplacementFieldTransform` that moves the positions `emcal correct`
/// wrote back to the measured ones (the direction of ITK transform files,
/// which 3D Slicer reads as the transform from parent), within what
/// export-field says wherever the model interpolates (on the default
/// field within 0.05 mm); both fields (the harder one on a seed whose
/// model folds space at fewer than 0.1% of its region's readings:
/// `a_correction_that_folds_space_...`).
#[test]
fn simpleitk_reads_the_h5_transform_as_the_inverse_of_the_correction() {
    for (field, seed) in [("default", "1"), ("harder", "3")] {
        let dir = tempfile::tempdir().unwrap();
        let s = simulated_fit(dir.path(), field, seed);
        let d = |n: &str| dir.path().join(n);
        let sp = |n: &str| s.join(n);
        let f = d("field.h5");
        let o = emcal(&["export-field", "--model", p(&d("model.json")), "--out", p(&f)]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        assert!(
            stderr(&o).contains("corrected positions to measured ones"),
            "{}",
            stderr(&o)
        );
        let said: f64 = stderr(&o)
            .split("back to the measured ones within ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .unwrap()
            .parse()
            .unwrap();
        for input in [sp("truth/grid_measured.csv"), d("sweep.csv")] {
            let out = d("corrected.csv");
            run_ok(&[
                "correct",
                "--model",
                p(&d("model.json")),
                "--in",
                p(&input),
                "--out",
                p(&out),
            ]);
            let Some(r) = sitk_peer(&f, &input, &out) else {
                return;
            };
            assert_eq!(r["transform"], "DisplacementFieldTransform", "{r}");
            assert_eq!(
                r["direction"],
                serde_json::json!([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
            );
            let n_in = r["inside"]["count"].as_u64().unwrap();
            let n_all = r["all"]["count"].as_u64().unwrap();
            let max_in = r["inside"]["max"].as_f64().unwrap();
            let line = format!(
                "{field} seed {seed} {}: {n_in} inside of {n_all}, max {max_in:.4} mean {:.5} mm; all: max {:.3} mm; {} off the grid",
                input.file_name().unwrap().to_string_lossy(),
                r["inside"]["mean"].as_f64().unwrap(),
                r["all"]["max"].as_f64().unwrap(),
                r["outside_grid"],
            );
            eprintln!("{line}");
            assert!(n_in as f64 > 0.5 * n_all as f64, "{line}");
            // what export-field said holds at the readings it checked
            // (1 mm apart) holds at these; on the default field within
            // the 0.05 mm the issue asks of the displacement fields
            assert!(max_in <= said + 0.002, "{line}: said {said} mm");
            if field == "default" {
                assert!(max_in <= 0.05, "{line}");
            }
        }
    }
}

/// The simulator's truth grid as pairs: static EM readings (each the mean
/// of `averaging` readings) and the true poses, like a robot or phantom.
fn grid_pairs(field: FieldKind, seed: u64, spacing_mm: f64, averaging: usize) -> (Rig, Vec<Pair>) {
    let rig = Rig::new(&SimOptions {
        seed,
        metal: field.metal(),
        static_averaging: averaging,
        ..SimOptions::default()
    });
    let g = rig.truth_grid(spacing_mm);
    let pairs = g
        .measured
        .iter()
        .zip(&g.truth)
        .enumerate()
        .map(|(i, (m, t))| Pair {
            t_s: i as f64,
            measured: *m,
            truth: *t,
            optical_frame: f64::NAN,
        })
        .collect();
    (rig, pairs)
}

/// Mean position error (mm) of a model over an independent truth grid
/// (7 mm, other nodes and tilts than the pairs' grid) of the same field,
/// read without noise: the model's own error against the truth.
fn grid_error_mm(field: FieldKind, seed: u64, model: &emcal::core::model::DistortionModel) -> (f64, f64) {
    let rig = Rig::new(&SimOptions {
        seed: seed + 100,
        metal: field.metal(),
        ..SimOptions::noise_free()
    });
    let grid = rig.truth_grid(7.0);
    let before = grid.mean_error_mm(|m: &Pose| *m);
    let after = grid.mean_error_mm(|m: &Pose| model.correct(m).receiver_in_transmitter);
    (before, after)
}

/// `fit --pairs` on a simulated 10 mm grid (static readings, averaged or
/// single) corrects an independent 7 mm grid of the same field to a tenth
/// of its distortion or better, and no worse than its report estimates,
/// for both fields and several seeds; the report names the chosen candidate.
#[test]
fn fit_pairs_from_a_simulated_grid_corrects_against_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut lines = vec![];
    for (field, seed, averaging) in [
        (FieldKind::Default, 1, 50),
        (FieldKind::Default, 2, 1),
        (FieldKind::Harder, 3, 50),
        (FieldKind::Harder, 4, 1),
    ] {
        let (_, pairs) = grid_pairs(field, seed, 10.0, averaging);
        let csv = dir.path().join(format!("pairs{seed}.csv"));
        emcal::io::pairs_csv::write_pairs(&csv, &pairs).unwrap();
        let model = dir.path().join(format!("model{seed}.json"));
        let report = dir.path().join(format!("report{seed}.json"));
        let o = emcal(&[
            "fit",
            "--pairs",
            p(&csv),
            "--out",
            p(&model),
            "--report",
            p(&report),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        assert!(stderr(&o).contains("latency: none"), "{}", stderr(&o));
        let loaded = emcal::io::model::load_model(&model).unwrap();
        let r = emcal::io::model::read_report(&report).unwrap();
        let fit = r.to_fit_report();
        assert_eq!(fit.latency.method, emcal::core::temporal::LatencyMethod::Paired);
        assert_eq!(fit.points.per_sweep, vec![pairs.len() - fit.rejected.total()]);
        // the chosen candidates are rows of the CV table and named in the reason
        for chosen in [&fit.cv.chosen_position, &fit.cv.chosen_orientation] {
            assert!(fit.cv.rows.iter().any(|row| &row.candidate == chosen));
            assert!(fit.cv.reason.contains(&chosen.label()), "{}", fit.cv.reason);
        }
        // a grid has one pair per voxel: all of it counts as covered, and
        // inside but where the residual gate took pairs (the harder field's
        // corner object: 52 of 1,323 on seed 3, inside 88%)
        assert!(
            fit.coverage_fraction > 0.95 && fit.inside_fraction > 0.85,
            "{fit:?}"
        );
        assert!(
            !fit.warnings.iter().any(|w| w.contains("coverage")),
            "{:?}",
            fit.warnings
        );
        let text = std::fs::read_to_string(&report).unwrap();
        assert!(text.contains("\"chosen_position\""), "{text}");
        if let Some(v) = crate::io::validate_with_jsonschema("report.schema.json", &report) {
            v.unwrap();
        }
        let (before, after) = grid_error_mm(field, seed, &loaded.model);
        let est = fit.cv.estimated_accuracy_mm;
        let line = format!(
            "{field:?} seed {seed} averaging {averaging}: {} pairs ({} rejected), inside {:.2}, chose {} / {}; grid \
             {before:.2} -> {after:.3} mm, estimated {est:.3} mm",
            pairs.len(),
            fit.rejected.total(),
            fit.inside_fraction,
            fit.cv.chosen_position.label(),
            fit.cv.chosen_orientation.label()
        );
        eprintln!("{line}");
        assert!(after < before / 10.0, "{line}");
        // the estimate never promises much more than the truth gives (it
        // may be pessimistic: spatial K-fold on a grid holds out whole blocks)
        assert!(after < 1.5 * est + 0.1, "{line}");
        lines.push(line);
    }
    assert_eq!(lines.len(), 4);
}

/// Two pairs files are cross-validated like the paper's two sweeps.
#[test]
fn two_pairs_files_use_the_two_fold_scheme() {
    let dir = tempfile::tempdir().unwrap();
    let (_, a) = grid_pairs(FieldKind::Default, 5, 10.0, 50);
    let (_, b) = grid_pairs(FieldKind::Default, 5, 13.0, 50);
    let (pa, pb) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    emcal::io::pairs_csv::write_pairs(&pa, &a).unwrap();
    emcal::io::pairs_csv::write_pairs(&pb, &b).unwrap();
    let (model, report) = (dir.path().join("m.json"), dir.path().join("r.json"));
    let o = emcal(&[
        "fit",
        "--pairs",
        p(&pa),
        "--pairs",
        p(&pb),
        "--out",
        p(&model),
        "--report",
        p(&report),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let r = emcal::io::model::read_report(&report).unwrap().to_fit_report();
    assert_eq!(r.cv.scheme, emcal::core::selection::CvScheme::TwoFold);
    assert_eq!(r.points.per_sweep.len(), 2);
    // --pairs goes alone
    let o = emcal(&["fit", "--pairs", p(&pa), "--setup", p(&pb), "--out", p(&model)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // and the pairs file is never the output
    let o = emcal(&["fit", "--pairs", p(&pa), "--out", p(&pa)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(emcal::io::pairs_csv::read_pairs(&pa).unwrap().len() == a.len());
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn malformed_pairs_files_name_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let header = emcal::io::pairs_csv::HEADER;
    let good = "1,2,3,1,0,0,0,1.5,2,3,1,0,0,0";
    for (body, line, says) in [
        (
            format!("{header}\n{good}\n1,2,3,1,0,0,0,4,5,6,1,0,0\n"),
            3,
            "expected 14 fields",
        ),
        (
            format!("# grid\n{header}\n\n{good}\n1,2,NaN,1,0,0,0,4,5,6,1,0,0,0\n"),
            5,
            "column z",
        ),
        (
            format!("{header}\n1,2,3,1,0,0,0,4,5,6,0.5,0,0,0\n"),
            2,
            "reference pose: quaternion",
        ),
        (
            format!("{header}\n{good}\n1,2,3,1,0,0,0,4,5,1e9,1,0,0,0\n"),
            3,
            "beyond",
        ),
        (format!("{header}\n1,2,3,1,0,0,0,4,5,1500,1,0,0,0\n"), 2, "apart"),
        (
            format!("{header}\n1,2,x,1,0,0,0,4,5,6,1,0,0,0\n"),
            2,
            "not a number",
        ),
        ("x,y,z\n1,2,3\n".into(), 1, "expected the header"),
    ] {
        let path = write(dir.path(), "bad.csv", &body);
        let e = emcal::io::pairs_csv::read_pairs(&path).unwrap_err();
        assert_eq!(e.line, Some(line), "{e}");
        assert!(e.to_string().contains(says), "{e}");
        let o = emcal(&["fit", "--pairs", p(&path), "--out", p(&dir.path().join("m.json"))]);
        assert_eq!(o.status.code(), Some(1));
        assert!(
            stderr(&o).contains(&format!("bad.csv:{line}: ")),
            "{}",
            stderr(&o)
        );
    }
    let empty = write(dir.path(), "empty.csv", "# nothing\n");
    assert!(
        emcal::io::pairs_csv::read_pairs(&empty)
            .unwrap_err()
            .to_string()
            .contains("empty file")
    );
    let none = write(dir.path(), "none.csv", &format!("{header}\n"));
    let o = emcal(&["fit", "--pairs", p(&none), "--out", p(&dir.path().join("m.json"))]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no pairs"), "{}", stderr(&o));
}

/// A pairs file round-trips exactly, and FORMATS.md's example reads.
#[test]
fn pairs_round_trip_and_the_documented_example_reads() {
    let dir = tempfile::tempdir().unwrap();
    let (_, pairs) = grid_pairs(FieldKind::Harder, 6, 40.0, 1);
    let path = dir.path().join("p.csv");
    emcal::io::pairs_csv::write_pairs(&path, &pairs).unwrap();
    let back = emcal::io::pairs_csv::read_pairs(&path).unwrap();
    assert_eq!(back.len(), pairs.len());
    for (a, b) in back.iter().zip(&pairs) {
        assert_eq!(a.measured.translation, b.measured.translation);
        assert_eq!(a.truth.translation, b.truth.translation);
        assert!(a.measured.rotation.angle_to(&b.measured.rotation) < 1e-12);
    }
    let block = crate::io::doc_blocks()
        .into_iter()
        .find(|b| b.contains(emcal::io::pairs_csv::HEADER))
        .expect("FORMATS.md shows a pairs CSV");
    let doc = write(dir.path(), "doc.csv", &block);
    assert_eq!(emcal::io::pairs_csv::read_pairs(&doc).unwrap().len(), 2);
}
