//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Mean position error (mm) over the simulator's static truth grid of
/// `correct(measured)` against the true poses (`|p| *p` for uncorrected).
pub fn mean_grid_error_mm(
    grid: &emcal::devices::sim::TruthGrid,
    correct: impl Fn(&emcal::core::pose::Pose) -> emcal::core::pose::Pose,
) -> f64 {
    grid.mean_error_mm(correct)
}

/// Run the built `emcal` with `args` and collect its output.
pub fn emcal(args: &[&str]) -> std::process::Output {
    std::process::Command::new(emcal_bin())
        .args(args)
        .output()
        .expect("cannot run emcal")
}

/// `emcal fit --setup SETUP --recording DIR/V.csv --recording DIR/W.csv
/// EXTRA...` on the two sweeps `emcal simulate` wrote into `dir`.
pub fn fit_sweeps(setup: &Path, dir: &Path, extra: &[&str]) -> std::process::Output {
    let (v, w) = (dir.join("V.csv"), dir.join("W.csv"));
    let mut args = vec![
        "fit",
        "--setup",
        p(setup),
        "--recording",
        p(&v),
        "--recording",
        p(&w),
    ];
    args.extend_from_slice(extra);
    emcal(&args)
}

/// A process's stderr as text.
pub fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path as a command-line argument (test paths are UTF-8).
pub fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Path of the built `emcal` binary.
pub fn emcal_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_emcal"))
}

/// Save a model file whose fields are constant (degree 0): the displacement
/// `position_mm` and the correcting rotation's vector part `orientation`,
/// valid over the default-size volume centred at `centre_mm`. For tests of
/// the paths that apply a model (correct, serve) without running a fit.
pub fn write_constant_model(
    path: &Path,
    centre_mm: [f64; 3],
    position_mm: [f64; 3],
    orientation: [f64; 3],
) -> emcal::core::model::DistortionModel {
    write_polynomial_model(path, centre_mm, 0, |_| position_mm, orientation)
}

/// [`write_constant_model`] with a position correction of `degree`: the
/// coefficient of each monomial (by its exponents, in coordinates
/// normalised by (100, 100, 10) mm about `centre_mm`) from `position`.
pub fn write_polynomial_model(
    path: &Path,
    centre_mm: [f64; 3],
    degree: u32,
    position: impl Fn([u32; 3]) -> [f64; 3],
    orientation: [f64; 3],
) -> emcal::core::model::DistortionModel {
    use emcal::core::basis::Normalisation;
    use emcal::core::calibration::{FitReport, PointCounts};
    use emcal::core::coverage::{SampledRegion, TargetVolume};
    use emcal::core::model::{DistortionModel, FieldFamily, PolynomialField, VectorField};
    use emcal::core::selection::{CvReport, CvScheme};
    use emcal::core::temporal::LatencyReport;
    let volume = TargetVolume {
        centre_mm,
        size_mm: TargetVolume::DEFAULT_SIZE_MM,
    };
    let field = |degree: u32, c: &dyn Fn([u32; 3]) -> [f64; 3]| {
        VectorField::Polynomial(PolynomialField {
            degree,
            normalisation: Normalisation {
                centre_mm,
                half_extent_mm: [100.0, 100.0, 10.0],
            },
            coefficients: emcal::core::basis::exponents(degree).into_iter().map(c).collect(),
        })
    };
    let model = DistortionModel {
        position: field(degree, &position),
        orientation: field(0, &|_| orientation),
        region: SampledRegion::whole(volume),
    };
    let report = FitReport {
        latency: LatencyReport::fixed(28.0),
        cv: CvReport {
            scheme: CvScheme::TwoFold,
            rows: vec![],
            chosen_position: FieldFamily::Polynomial { degree },
            chosen_orientation: FieldFamily::Polynomial { degree: 0 },
            reason: String::new(),
            estimated_accuracy_mm: 0.0,
            estimated_accuracy_deg: 0.0,
            eq18_position_mm: 0.0,
            eq18_orientation_deg: 0.0,
            noise_position_rms_mm: 0.0,
            noise_orientation_rms_deg: 0.0,
            held_out_inside_fraction: 1.0,
        },
        points: PointCounts {
            per_sweep: vec![],
            total: 0,
            dropped: 0,
            invalid: 0,
        },
        rejected: Default::default(),
        volume,
        coverage_fraction: 1.0,
        inside_fraction: 1.0,
        uncorrected_mean_mm: 0.0,
        corrected_residual_mean_mm: 0.0,
        better_than_uncorrected: true,
        warnings: vec![],
        witness: None,
    };
    emcal::io::model::save_model(path, &model, &report).unwrap();
    model
}

/// Held by every test that opens pseudo-terminals (device emulators): the
/// kernel reuses `/dev/pts/N` numbers as soon as one is closed, so a driver
/// that reconnects after its emulator "unplugged" could otherwise open the
/// next test's emulator. Poisoning (a failed test) does not block the rest.
pub fn serial_devices() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
