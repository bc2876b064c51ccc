//! The latency search's data: the magnetic samples that can meet their
//! optical track within the lag range, grouped into blocks (the local
//! windows of the distortion model) and clusters (for the robust
//! variance), with the distortion model's design rows and Gram matrices.

use super::track::Track;
use super::{MIN_POINTS, TemporalError};
use crate::core::basis::{Normalisation, eval_into, n_terms};
use crate::core::hybrid::{HybridError, Setup};
use crate::core::sample::{Recording, Tool};
use nalgebra::Vector3;
use std::collections::HashMap;

/// Length of the windows of the local (offset + linear) distortion model (s).
const WINDOW_S: f64 = 1.0;
/// Length scale of the local linear term (mm); only conditions the ridge.
const LOCAL_SCALE_MM: f64 = 50.0;
/// Ridge on the local linear coefficients (in units of LOCAL_SCALE_MM): a
/// weak prior that only steadies directions the strokes do not span.
const LOCAL_RIDGE: f64 = 1e-3;
/// Ridge on the non-constant polynomial coefficients, per point.
const POLYNOMIAL_RIDGE_PER_POINT: f64 = 1e-7;
/// Cell size of the spatial clusters of the cluster-robust variance (mm).
const CLUSTER_MM: f64 = 50.0;
/// A window is kept when it holds at least this many points per basis term.
const MIN_POINTS_PER_TERM: usize = 3;

/// How the distortion is modelled while the lag is searched.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Design {
    /// Offset plus linear term in position per short time window.
    Windowed,
    /// One polynomial in position of this total degree over everything.
    Polynomial(u32),
}

/// Magnetic samples with their nuisance (distortion) design, and the
/// optical tracks they are compared against.
pub(super) struct Problem {
    pub(super) tracks: Vec<Track>,
    /// Magnetic timestamp of each sample (s).
    pub(super) t_s: Vec<f64>,
    /// Measured receiver position of each sample (transmitter frame, mm).
    pub(super) measured_mm: Vec<Vector3<f64>>,
    /// Index of the recording (and track) each sample belongs to.
    pub(super) recording: Vec<usize>,
    /// Block of each sample: the distortion model has its own coefficients per block.
    pub(super) block: Vec<usize>,
    /// Cluster of each sample for the cluster-robust variance.
    pub(super) cluster: Vec<usize>,
    /// Design rows of the distortion model, `terms` per sample.
    pub(super) design: Vec<f64>,
    pub(super) terms: usize,
    pub(super) blocks: usize,
    pub(super) clusters: usize,
    /// Gram matrix `X^T X` per block over all samples (lower triangle used).
    pub(super) gram: Vec<f64>,
    /// Ridge added to the Gram diagonal, per term.
    pub(super) ridge: Vec<f64>,
    /// Mean magnetic timestamp: the reference time of the drift (s).
    pub(super) t_ref_s: f64,
    pub(super) duration_s: f64,
}

/// The magnetic samples of all recordings that overlap their optical
/// track at some lag of the search range, in recording then time order.
#[derive(Default)]
struct MagneticSamples {
    t_s: Vec<f64>,
    measured_mm: Vec<Vector3<f64>>,
    recording: Vec<usize>,
}

impl MagneticSamples {
    fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Keep the samples whose `keep` entry is true.
    fn retain(&mut self, keep: &[bool]) {
        fn kept<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
            v.iter().zip(keep).filter(|(_, k)| **k).map(|(x, _)| *x).collect()
        }
        self.t_s = kept(&self.t_s, keep);
        self.measured_mm = kept(&self.measured_mm, keep);
        self.recording = kept(&self.recording, keep);
    }
}

impl Problem {
    pub(super) fn new(
        recordings: &[&Recording],
        setup: &Setup,
        design: Design,
        max_lag_s: f64,
    ) -> Result<Self, TemporalError> {
        let (tracks, mut samples) = overlapping_samples(recordings, setup, max_lag_s)?;
        if samples.len() < MIN_POINTS {
            return Err(TemporalError::TooLittleMotion(format!(
                "only {} valid magnetic samples overlap the optical data (need {MIN_POINTS})",
                samples.len()
            )));
        }
        let terms = match design {
            Design::Windowed => 4,
            Design::Polynomial(degree) => n_terms(degree),
        };
        let (raw_block, raw_cluster) = match design {
            Design::Windowed => {
                let windows = time_windows(&samples, recordings.len(), WINDOW_S);
                (windows.clone(), windows)
            }
            // Spatial cells: the model error of a polynomial fit is smooth
            // in space, so residuals that share a cell are correlated
            // whenever the sweep passes it, whatever the time.
            Design::Polynomial(_) => (
                vec![0; samples.len()],
                spatial_cells(&samples.measured_mm, CLUSTER_MM),
            ),
        };
        let keep = in_windows_of_at_least(&raw_block, MIN_POINTS_PER_TERM * terms);
        let (block, blocks) = dense_ids(&raw_block, &keep);
        let (cluster, clusters) = dense_ids(&raw_cluster, &keep);
        samples.retain(&keep);
        if samples.len() < MIN_POINTS || blocks == 0 {
            return Err(TemporalError::TooLittleMotion(format!(
                "only {} magnetic samples in windows long enough for a local model",
                samples.len()
            )));
        }
        let (design_rows, ridge) = match design {
            Design::Windowed => windowed_design(&samples.measured_mm, &block, blocks),
            Design::Polynomial(degree) => polynomial_design(&samples.measured_mm, degree),
        };
        let gram = block_grams(&design_rows, terms, &block, blocks);
        let n = samples.len();
        let t_ref_s = samples.t_s.iter().sum::<f64>() / n as f64;
        let duration_s = samples.t_s.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b))
            - samples.t_s.iter().fold(f64::INFINITY, |a, &b| a.min(b));
        Ok(Self {
            tracks,
            t_s: samples.t_s,
            measured_mm: samples.measured_mm,
            recording: samples.recording,
            block,
            cluster,
            design: design_rows,
            terms,
            blocks,
            clusters,
            gram,
            ridge,
            t_ref_s,
            duration_s,
        })
    }

    /// The same points under the polynomial design of a lower degree:
    /// the basis is graded, so its columns and Gram matrix are the leading
    /// ones of this problem's (same normalisation, same points). None
    /// unless this is a one-block polynomial problem of at least `degree`.
    pub(super) fn reduced(&self, degree: u32) -> Option<Problem> {
        let terms = n_terms(degree);
        if self.blocks != 1 || terms > self.terms {
            return None;
        }
        let k = self.terms;
        let design = self
            .design
            .chunks_exact(k)
            .flat_map(|row| &row[..terms])
            .copied()
            .collect();
        let mut gram = vec![0.0; terms * terms];
        for j in 0..terms {
            gram[j * terms..(j + 1) * terms].copy_from_slice(&self.gram[j * k..j * k + terms]);
        }
        Some(Problem {
            tracks: self.tracks.clone(),
            t_s: self.t_s.clone(),
            measured_mm: self.measured_mm.clone(),
            recording: self.recording.clone(),
            block: self.block.clone(),
            cluster: self.cluster.clone(),
            design,
            terms,
            blocks: 1,
            clusters: self.clusters,
            gram,
            ridge: self.ridge[..terms].to_vec(),
            t_ref_s: self.t_ref_s,
            duration_s: self.duration_s,
        })
    }

    /// Design row of sample `i`.
    pub(super) fn row(&self, i: usize) -> &[f64] {
        &self.design[i * self.terms..(i + 1) * self.terms]
    }
}

/// The optical track of every recording, and the valid magnetic samples
/// that fall within `max_lag_s` of its usable span.
fn overlapping_samples(
    recordings: &[&Recording],
    setup: &Setup,
    max_lag_s: f64,
) -> Result<(Vec<Track>, MagneticSamples), TemporalError> {
    let mut tracks = Vec::with_capacity(recordings.len());
    let mut samples = MagneticSamples::default();
    for (r, recording) in recordings.iter().enumerate() {
        let track = Track::new(recording, setup)?;
        let magnetic = recording.stream(Tool::Receiver);
        if magnetic.is_empty() {
            return Err(HybridError::MissingTool("magnetic receiver").into());
        }
        let (t0, t1) = track.usable_span_s();
        for i in 0..magnetic.len() {
            let t_s = magnetic.t_s[i];
            let p = magnetic.poses[i].translation.vector;
            if !magnetic.valid[i] || !t_s.is_finite() || !p.iter().all(|v| v.is_finite()) {
                continue;
            }
            if t_s + max_lag_s < t0 || t_s - max_lag_s > t1 {
                continue;
            }
            samples.t_s.push(t_s);
            samples.measured_mm.push(p);
            samples.recording.push(r);
        }
        tracks.push(track);
    }
    Ok((tracks, samples))
}

/// Id of the time window of `window_s` (counted from each recording's
/// first sample) of every sample, numbered in sample order.
fn time_windows(samples: &MagneticSamples, recordings: usize, window_s: f64) -> Vec<usize> {
    let mut first_t_s = vec![f64::INFINITY; recordings];
    for (t, &r) in samples.t_s.iter().zip(&samples.recording) {
        first_t_s[r] = first_t_s[r].min(*t);
    }
    let key = |i: usize| {
        let r = samples.recording[i];
        (r, ((samples.t_s[i] - first_t_s[r]) / window_s).floor() as i64)
    };
    let mut ids = Vec::with_capacity(samples.len());
    let mut id = 0usize;
    for i in 0..samples.len() {
        if i > 0 && key(i) != key(i - 1) {
            id += 1;
        }
        ids.push(id);
    }
    ids
}

/// Id of the cubic cell of `cell_mm` holding each point, numbered in order of first use.
fn spatial_cells(points_mm: &[Vector3<f64>], cell_mm: f64) -> Vec<usize> {
    let mut ids = HashMap::new();
    points_mm
        .iter()
        .map(|p| {
            let key: [i64; 3] = std::array::from_fn(|ax| (p[ax] / cell_mm).floor() as i64);
            let next = ids.len();
            *ids.entry(key).or_insert(next)
        })
        .collect()
}

/// Which points lie in a window (id of `ids`) holding at least `min_points`.
fn in_windows_of_at_least(ids: &[usize], min_points: usize) -> Vec<bool> {
    let mut count = vec![0usize; ids.iter().max().map_or(0, |b| b + 1)];
    for &b in ids {
        count[b] += 1;
    }
    ids.iter().map(|&b| count[b] >= min_points).collect()
}

/// The ids of the kept points renumbered densely in order of first use,
/// and how many distinct ones there are.
fn dense_ids(ids: &[usize], keep: &[bool]) -> (Vec<usize>, usize) {
    let mut dense = HashMap::new();
    let mut out = Vec::with_capacity(ids.len());
    for (&raw, _) in ids.iter().zip(keep).filter(|(_, k)| **k) {
        let next = dense.len();
        out.push(*dense.entry(raw).or_insert(next));
    }
    (out, dense.len())
}

/// Design rows `1, (p - centre_of_window) / LOCAL_SCALE_MM` (offset plus
/// linear term per window), and the ridge that steadies the linear terms.
fn windowed_design(measured_mm: &[Vector3<f64>], block: &[usize], blocks: usize) -> (Vec<f64>, Vec<f64>) {
    let mut sum_mm = vec![Vector3::zeros(); blocks];
    let mut count = vec![0.0; blocks];
    for (p, &b) in measured_mm.iter().zip(block) {
        sum_mm[b] += p;
        count[b] += 1.0;
    }
    let mut rows = Vec::with_capacity(4 * measured_mm.len());
    for (p, &b) in measured_mm.iter().zip(block) {
        rows.push(1.0);
        rows.extend((0..3).map(|ax| (p[ax] - sum_mm[b][ax] / count[b]) / LOCAL_SCALE_MM));
    }
    let mut ridge = vec![LOCAL_RIDGE; 4];
    ridge[0] = 0.0;
    (rows, ridge)
}

/// Monomial rows of total degree <= `degree` on the points' bounding box
/// mapped to the unit cube, and a tiny ridge on the non-constant terms.
fn polynomial_design(measured_mm: &[Vector3<f64>], degree: u32) -> (Vec<f64>, Vec<f64>) {
    let terms = n_terms(degree);
    let points: Vec<[f64; 3]> = measured_mm.iter().map(|p| (*p).into()).collect();
    let normalisation = Normalisation::from_points(&points).unwrap_or(Normalisation::IDENTITY);
    let mut rows = vec![0.0; points.len() * terms];
    for (p, row) in points.iter().zip(rows.chunks_exact_mut(terms)) {
        eval_into(normalisation.apply(*p), degree, row);
    }
    let mut ridge = vec![POLYNOMIAL_RIDGE_PER_POINT * points.len() as f64; terms];
    ridge[0] = 0.0;
    (rows, ridge)
}

/// `X^T X` of each block's design rows (lower triangle filled).
fn block_grams(design: &[f64], terms: usize, block: &[usize], blocks: usize) -> Vec<f64> {
    let k = terms;
    let mut gram = vec![0.0; blocks * k * k];
    for (row, &b) in design.chunks_exact(k).zip(block) {
        let g = &mut gram[b * k * k..(b + 1) * k * k];
        for j in 0..k {
            for l in 0..=j {
                g[j * k + l] += row[j] * row[l];
            }
        }
    }
    gram
}
