//! The lag search shared by both estimators: a coarse grid of the profile
//! cost (on two threads), Newton refinement of the estimating equations,
//! the optional drift, and the check for a second, nearly as good minimum.

use super::equations::{Fit, GridCost, Scratch};
use super::problem::Problem;
use super::{LatencyOptions, MIN_DRIFT_DURATION_S, MIN_POINTS, MIN_SPEED_MM_S, TemporalError, median};

/// Coarse grid step of the lag search (s).
pub(super) const GRID_STEP_S: f64 = 0.005;
/// Newton steps at most (each is one pass over the data).
const MAX_NEWTON_STEPS: usize = 12;
/// Newton stops once the lag step is below this (s) ...
const LAG_TOLERANCE_S: f64 = 1e-6;
/// ... and the drift step below this (ppm).
const DRIFT_TOLERANCE_PPM: f64 = 0.2;
/// Largest drift change of one Newton step (ppm).
const MAX_DRIFT_STEP_PPM: f64 = 500.0;
/// Drift estimates looser than this (ppm, one sigma) are dropped (drift fixed at 0).
const DRIFT_MAX_SIGMA_PPM: f64 = 100.0;
/// A candidate lag whose distortion model moves the measured points by more
/// than this fraction of the motion itself is implausible (a fitted
/// Jacobian near -2 is how a half-period alias of periodic strokes looks).
const MAX_GAIN: f64 = 1.0;
/// Two minima of the lag cost closer than this in chi-square are ambiguous.
const AMBIGUITY_CHI2: f64 = 9.0;

/// What the search found, before it becomes a report.
pub(super) struct Outcome {
    pub(super) fit: Fit,
    pub(super) drift_estimated: bool,
    /// A second lag that fits almost as well, if any.
    pub(super) ambiguous: Option<f64>,
    pub(super) t_ref_s: f64,
    pub(super) notes: Vec<String>,
}

/// One lag of the coarse grid and its cost (None: nothing to fit).
type GridPoint = (f64, Option<GridCost>);

impl Problem {
    /// Newton iterations of the estimating equations from `latency_s`
    /// (with the drift from 0 when `drift`).
    pub(super) fn refine(&self, latency_s: f64, drift: bool, sc: &mut Scratch) -> Option<Fit> {
        let unknowns = if drift { 2 } else { 1 };
        let (mut latency_s, mut drift_ppm) = (latency_s, 0.0);
        // The usable set changes as samples cross gap edges, which can make
        // plain Newton cycle by a few tens of microseconds: halve the step
        // whenever it reverses.
        let mut damping = 1.0;
        let mut previous_lag_step = 0.0;
        for _ in 0..MAX_NEWTON_STEPS {
            let (step, _) = self.iv_pass(latency_s, drift_ppm, unknowns, false, sc)?;
            if step[0] * previous_lag_step < 0.0 {
                damping *= 0.5;
            }
            previous_lag_step = step[0];
            let lag_step = (damping * step[0]).clamp(-GRID_STEP_S, GRID_STEP_S);
            let drift_step = (damping * step[1]).clamp(-MAX_DRIFT_STEP_PPM, MAX_DRIFT_STEP_PPM);
            latency_s += lag_step;
            drift_ppm += drift_step;
            if lag_step.abs() < LAG_TOLERANCE_S && drift_step.abs() < DRIFT_TOLERANCE_PPM {
                break;
            }
        }
        self.iv_pass(latency_s, drift_ppm, unknowns, true, sc)
            .and_then(|(_, f)| f)
    }

    /// Median optical speed over all tracks (mm/s).
    fn median_track_speed_mm_s(&self) -> f64 {
        let mut v = vec![];
        for track in &self.tracks {
            track.speeds(&mut v);
        }
        median(&mut v)
    }
}

/// The profile cost at every lag of `lags`, in order. The evaluations are
/// independent, so they are split over up to two threads (the fit runs off
/// the UI thread; the machines here have two cores); the result does not
/// depend on the split.
fn grid_costs(problem: &Problem, lags: &[f64]) -> Vec<GridPoint> {
    let eval = |part: &[f64]| -> Vec<GridPoint> {
        let mut sc = problem.scratch();
        part.iter()
            .map(|&l| (l, problem.grid_cost(l, 0.0, &mut sc)))
            .collect()
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(2));
    if threads < 2 || lags.len() < 8 {
        return eval(lags);
    }
    let (first, second) = lags.split_at(lags.len() / 2);
    std::thread::scope(|scope| {
        let other = scope.spawn(|| eval(second));
        let mut out = eval(first);
        // the evaluation does not panic on data; a panic there is a bug
        match other.join() {
            Ok(rest) => out.extend(rest),
            Err(panic) => std::panic::resume_unwind(panic),
        }
        out
    })
}

/// A grid cost that may be the lag: enough points, and a distortion model
/// that does not mirror the motion.
fn plausible(cost: &Option<GridCost>) -> bool {
    cost.is_some_and(|c| c.points >= MIN_POINTS && c.gain < MAX_GAIN)
}

fn mean_square(cost: &Option<GridCost>) -> f64 {
    cost.map_or(f64::INFINITY, |c| c.mean_square_mm2)
}

/// Grid search of the profile cost, then Newton refinement, drift, and the
/// ambiguity check shared by both estimators.
pub(super) fn search(problem: &Problem, options: &LatencyOptions) -> Result<Outcome, TemporalError> {
    search_with(problem, problem, GRID_STEP_S, options)
}

/// As [`search`], with the coarse grid run on a cheaper `grid_problem`
/// (same points, simpler distortion model) at `grid_step_s`.
pub(super) fn search_with(
    problem: &Problem,
    grid_problem: &Problem,
    grid_step_s: f64,
    options: &LatencyOptions,
) -> Result<Outcome, TemporalError> {
    let mut notes = vec![];
    let speed = problem.median_track_speed_mm_s();
    if speed.is_nan() || speed < MIN_SPEED_MM_S {
        return Err(TemporalError::TooLittleMotion(format!(
            "median tool speed {speed:.1} mm/s (need >= {MIN_SPEED_MM_S} mm/s)"
        )));
    }
    let max_s = (options.max_abs_latency_ms.abs() * 1e-3).max(grid_step_s);
    let steps = (max_s / grid_step_s).ceil() as i64;
    let lags: Vec<f64> = (-steps..=steps).map(|j| j as f64 * grid_step_s).collect();
    let grid = grid_costs(grid_problem, &lags);
    let best = grid
        .iter()
        .enumerate()
        .filter(|(_, (_, cost))| plausible(cost))
        .min_by(|a, b| mean_square(&a.1.1).total_cmp(&mean_square(&b.1.1)))
        .map(|(i, _)| i)
        .ok_or_else(|| {
            TemporalError::TooLittleMotion("no lag in the search range gives a plausible fit".into())
        })?;
    let mut sc = problem.scratch();
    let no_fit = || TemporalError::TooLittleMotion("the lag refinement found too few usable samples".into());
    let mut fit = problem.refine(grid[best].0, false, &mut sc).ok_or_else(no_fit)?;
    let mut drift_estimated = false;
    if options.estimate_drift {
        match add_drift(problem, &fit, &mut sc) {
            Ok(with_drift) => {
                fit = with_drift;
                drift_estimated = true;
            }
            Err(note) => notes.push(note),
        }
    }
    let ambiguous = second_minimum(&grid, best, &fit);
    if let Some(l) = ambiguous {
        notes.push(format!(
            "ambiguous: a lag of {:.0} ms fits almost as well (periodic motion?); vary the strokes",
            l * 1e3
        ));
    }
    Ok(Outcome {
        fit,
        drift_estimated,
        ambiguous,
        t_ref_s: problem.t_ref_s,
        notes,
    })
}

/// The lag-only `fit` refined with the drift, or the note saying why the
/// drift stays 0.
fn add_drift(problem: &Problem, fit: &Fit, sc: &mut Scratch) -> Result<Fit, String> {
    if problem.duration_s < MIN_DRIFT_DURATION_S {
        return Err(format!(
            "recording of {:.1} s is too short to estimate clock drift (>= {MIN_DRIFT_DURATION_S} s): assumed 0",
            problem.duration_s
        ));
    }
    match problem.refine(fit.latency_s, true, sc) {
        Some(f) if f.drift_sigma_ppm() <= DRIFT_MAX_SIGMA_PPM => Ok(f),
        Some(f) => Err(format!(
            "clock drift not identifiable (sigma {:.0} ppm): assumed 0",
            f.drift_sigma_ppm()
        )),
        None => Err("clock drift could not be fitted: assumed 0".into()),
    }
}

/// Another local minimum of the grid nearly as good as the best one (in
/// chi-square at the fit's residual variance) and away from the refined
/// lag: periodic motion that does not tell the lag apart from its aliases.
fn second_minimum(grid: &[GridPoint], best: usize, fit: &Fit) -> Option<f64> {
    let sigma_s = fit.sigma_s();
    let kappa = (fit.var_sandwich[0] / fit.var_naive[0]).max(1.0);
    let (best_cost, best_points) = grid[best].1.map_or((0.0, 0), |c| (c.mean_square_mm2, c.points));
    for i in 1..grid.len().saturating_sub(1) {
        let (lag_s, cost) = grid[i];
        let Some(cost) = cost else { continue };
        if !plausible(&Some(cost)) || (lag_s - fit.latency_s).abs() <= (4.0 * sigma_s).max(0.02) {
            continue;
        }
        let c = cost.mean_square_mm2;
        if c > mean_square(&grid[i - 1].1) || c > mean_square(&grid[i + 1].1) {
            continue;
        }
        let chi2 = (c - best_cost) * (3 * best_points) as f64 / (fit.sigma2_mm2 * kappa);
        if chi2 < AMBIGUITY_CHI2 {
            return Some(lag_s);
        }
    }
    None
}
