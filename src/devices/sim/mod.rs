//! The simulated hybrid rig: a smooth, non-polynomial distortion field
//! (transmitter dipoles, a metal plate's image, an induced dipole, solved
//! for position and orientation like a DC tracker), optical and EM noise per
//! Table 1 of the paper, latency, rates, jitter, drift, drop-outs, errors in
//! the fixed transforms, a free-hand hand model and the sweep patterns A-E.
//! Seeded and reproducible. Writes the same recordings as real devices.
//!
//! Frames (`docs/METHOD.md` section 1): the camera sees the generator marker (fixed) and the
//! stylus marker; the EM tracker reports `receiver_in_transmitter`. The true
//! fixed transforms differ slightly from [`Rig::nominal_setup`] (what the
//! user calibrated), and
//! `stylus_marker_in_camera = generator_marker_in_camera * transmitter_in_generator_marker
//!     * receiver_in_transmitter * receiver_in_stylus_marker^-1` with the true ones.
//!
//! Sweeps (Fig. 8 of the paper, ~40 mm/s): A one line (~3.5 s per sweep),
//! B a coarse zig-zag (~10 s), C/D/E rasters of 3/5/9 rows (~20/30/50 s);
//! V runs its rows along x, V' along y. The hand varies its speed by +-30%,
//! wanders, trembles (8-12 Hz, sub-mm), sways off the ideal line (+-12 mm),
//! goes up and down through the slab and tilts the rod by up to ~25 deg
//! ([`SweepStyle::Swaying`], the default). [`SweepStyle::Straight`] is a
//! careful operator instead: straight passes edge to edge (B/C/D/E: 2/3/5/9)
//! without sway. Defaults give a mean uncorrected error of ~22 mm on the
//! truth grid; [`FieldKind::Harder`] puts metal nearer to the volume.
//!
//! Clocks follow [`crate::core::temporal::ClockCorrection`] exactly: optical
//! stamps are the physical time (plus jitter); a magnetic sample stamped
//! `t_m` shows the instant `t_m - latency_s - drift_ppm * 1e-6 * t_m`.

mod field;
mod motion;
mod reference;
mod scenario;

pub use field::{Field, FieldKind, MetalGeometry, Solution};
pub use motion::{RigTurns, SweepPath};
pub use reference::{PositionPair, ReferencePolynomial, paper_method, spearman};
pub use scenario::{OBJECT_GAP_MM, OBJECT_POLARISABILITY, PLATE_MOVE_MM, TRANSMITTER_SHIFT_MM, WorldChange};

use crate::core::coverage::TargetVolume;
use crate::core::hybrid::Setup;
use crate::core::pose::Pose;
use crate::core::sample::{Device, Recording, Sample, Tool};
use motion::{Hand, Motion, Path};
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::sync::Arc;

/// The paper's sweep patterns (Fig. 8): A one straight line ... E dense.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Pattern {
    A,
    B,
    C,
    D,
    E,
}

/// How the simulated operator sweeps (the paths of the patterns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum SweepStyle {
    /// A free hand (the default, and what the accuracy tests were tuned on):
    /// B a coarse zig-zag, C/D/E rasters of 3/5/9 rows; the hand sways off
    /// its lines by +-12 mm and bobs up and down through the slab by +-70%
    /// of its half thickness.
    #[default]
    Swaying,
    /// A careful operator: straight passes without sideways sway, spanning
    /// the volume edge to edge and evenly spaced from one edge to the other
    /// (B 2 passes, so V and V' together go around the edge; C 3, ~100 mm
    /// apart in the paper's 200 mm volume; D 5; E 9; A the same line).
    /// Consecutive passes alternate between the heights
    /// `+-SimOptions::straight_pass_z_mm` and the hand bobs slowly by
    /// `SimOptions::straight_bob_mm` (300-500 mm wavelength). The hand's
    /// tremor, slow wander (a few mm), speed variation and rod tilts stay.
    Straight,
}

/// Kind of dedicated latency recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatencyKind {
    /// Fast varied motion with the metal removed (no distortion).
    MetalFree,
    /// Quick back-and-forth strokes inside the distorted volume.
    InPlace,
}

/// Everything about the simulated rig; `Default` is the paper's set-up.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub seed: u64,
    /// EM latency relative to optical (s); 0.028 by default.
    pub latency_s: f64,
    /// EM clock drift (ppm), per `ClockCorrection`'s convention with
    /// `t_ref_s = 0`; 0 by default.
    pub drift_ppm: f64,
    /// EM sample rate (Hz), 40 by default (miniBIRD: 40-100).
    pub em_rate_hz: f64,
    /// Optical sample rate (Hz), 20 by default (Polaris: 20-60).
    pub optical_rate_hz: f64,
    /// The target volume in the transmitter frame.
    pub volume: TargetVolume,
    /// Strength of the metal (1 = the paper's plate, 0 = metal-free).
    pub metal_scale: f64,
    /// Geometry of the metal (transmitter frame).
    pub metal: MetalGeometry,
    /// EM position noise, total RMS over the three axes (mm); 1.8.
    pub em_position_noise_rms_mm: f64,
    /// EM orientation noise, RMS rotation angle (deg); 0.3.
    pub em_orientation_noise_deg: f64,
    /// Optical marker position noise, total RMS (mm); 0.35.
    pub optical_position_noise_rms_mm: f64,
    /// Optical marker orientation noise, RMS rotation angle (deg); 0.03.
    pub optical_orientation_noise_deg: f64,
    /// Standard deviation of the host timestamp jitter (s); 0.001.
    pub timestamp_jitter_s: f64,
    /// Mean rate of stylus occlusions (per s); 0.1.
    pub optical_dropout_rate_hz: f64,
    /// Shortest and longest occlusion (s).
    pub optical_dropout_s: [f64; 2],
    /// Fraction of EM samples flagged invalid by the device; 0.002.
    pub em_invalid_fraction: f64,
    /// Size of the error of each fixed transform in `nominal_setup()`:
    /// translation (mm) and rotation (deg); 0.3 mm and 0.2 deg.
    pub setup_error_mm: f64,
    pub setup_error_deg: f64,
    /// Readings averaged per node of the truth grid (static measurement); 50.
    pub static_averaging: usize,
    /// Largest tilt of the rod during sweeps (deg, about x and y); 25.
    pub max_tilt_deg: f64,
    /// Largest roll of the rod about the vertical (deg); 20.
    pub max_roll_deg: f64,
    /// Length of the metal-free latency recording (s); 40 (with the EM
    /// noise of Table 1, 40 s of fast motion pin the lag to ~0.15 ms).
    pub metal_free_latency_s: f64,
    /// Length of the in-place latency strokes (s); 15.
    pub in_place_latency_s: f64,
    /// How the operator sweeps; [`SweepStyle::Swaying`] by default.
    pub sweep_style: SweepStyle,
    /// [`SweepStyle::Straight`]: height of the passes above and below the
    /// volume's mid-plane, alternating pass by pass (mm); 5.
    pub straight_pass_z_mm: f64,
    /// [`SweepStyle::Straight`]: amplitude of the hand's slow up-and-down
    /// motion along the passes (mm, 0 for none); 3.
    pub straight_bob_mm: f64,
    /// Where the rod is turned in the rig step (transmitter frame, mm):
    /// near the transmitter, where the metal distorts least (the
    /// distortion grows as the fourth power of the distance: 0.03 mm and
    /// 0.08 deg at 40 mm, 1.3 mm and 1.4 deg at 100 mm on the default
    /// field); (0, 0, 30).
    pub rig_centre_mm: [f64; 3],
    /// Length of the rig step's turns (s); 20.
    pub rig_duration_s: f64,
    /// A witness EM receiver fixed to the table at this place (transmitter
    /// frame, mm; [`Tool::Witness`] samples at the EM rate, the same noise
    /// and field as the rod's receiver); None (the default) for none. The
    /// table stays in the room: when the transmitter slips in its mount
    /// ([`WorldChange::TransmitterShifted`]) the witness moves the other way
    /// in its frame. [`SimOptions::witness_beside_volume`] is a place.
    pub witness_mm: Option<[f64; 3]>,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            seed: 1,
            latency_s: 0.028,
            drift_ppm: 0.0,
            em_rate_hz: 40.0,
            optical_rate_hz: 20.0,
            volume: TargetVolume {
                centre_mm: [0.0, 0.0, 200.0],
                size_mm: TargetVolume::DEFAULT_SIZE_MM,
            },
            metal_scale: 1.0,
            metal: MetalGeometry::default(),
            em_position_noise_rms_mm: 1.8,
            em_orientation_noise_deg: 0.3,
            optical_position_noise_rms_mm: 0.35,
            optical_orientation_noise_deg: 0.03,
            timestamp_jitter_s: 0.001,
            optical_dropout_rate_hz: 0.1,
            optical_dropout_s: [0.15, 0.6],
            em_invalid_fraction: 0.002,
            setup_error_mm: 0.3,
            setup_error_deg: 0.2,
            static_averaging: 50,
            max_tilt_deg: 25.0,
            max_roll_deg: 20.0,
            metal_free_latency_s: 40.0,
            in_place_latency_s: 15.0,
            sweep_style: SweepStyle::Swaying,
            straight_pass_z_mm: 5.0,
            straight_bob_mm: 3.0,
            rig_centre_mm: [0.0, 0.0, 30.0],
            rig_duration_s: 20.0,
            witness_mm: None,
        }
    }
}

impl SimOptions {
    /// A witness's place on the table: 30 mm beyond the target volume's
    /// corner at -x, -y, on its mid-plane (out of the operator's way).
    pub fn witness_beside_volume(&self) -> [f64; 3] {
        let v = &self.volume;
        [
            v.centre_mm[0] - 0.5 * v.size_mm[0] - 30.0,
            v.centre_mm[1] - 0.5 * v.size_mm[1] - 30.0,
            v.centre_mm[2],
        ]
    }

    /// The default rig with every imperfection except the metal switched
    /// off: no noise, jitter, drop-outs, invalid samples or set-up errors
    /// (latency and drift stay as set).
    pub fn noise_free() -> Self {
        Self {
            em_position_noise_rms_mm: 0.0,
            em_orientation_noise_deg: 0.0,
            optical_position_noise_rms_mm: 0.0,
            optical_orientation_noise_deg: 0.0,
            timestamp_jitter_s: 0.0,
            optical_dropout_rate_hz: 0.0,
            em_invalid_fraction: 0.0,
            setup_error_mm: 0.0,
            setup_error_deg: 0.0,
            static_averaging: 1,
            ..Self::default()
        }
    }
}

/// The simulator's truth grid: what the EM tracker reports at each static
/// node (averaged like a careful static measurement) and the true pose.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthGrid {
    pub measured: Vec<Pose>,
    pub truth: Vec<Pose>,
    /// Nodes where the tracker's pose solve failed (far outside its range);
    /// their `measured` pose is the truth. 0 on the defined set-ups.
    pub failed: usize,
}

/// Ground truth of one magnetic sample of a simulated recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagneticTruth {
    /// The sample's host timestamp (s), as in the recording.
    pub t_host_s: f64,
    /// The physical instant the sample shows (optical time base, s).
    pub t_physical_s: f64,
    /// Where the receiver really was.
    pub receiver_in_transmitter: Pose,
    /// What the tracker reported before noise (the distorted reading).
    pub reading_noise_free: Pose,
}

/// A recording together with the simulator's ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedRecording {
    pub recording: Recording,
    /// One entry per magnetic sample, in recording order (invalid ones included).
    pub magnetic_truth: Vec<MagneticTruth>,
}

#[derive(Debug)]
struct Inner {
    options: SimOptions,
    field: Field,
    free_space: Field,
    hemisphere: Vector3<f64>,
    true_setup: Setup,
    nominal_setup: Setup,
    generator_marker_in_camera: Pose,
    /// Phase of the EM and optical sample grids (s), anchored at t = 0.
    em_phase_s: f64,
    optical_phase_s: f64,
    base_rotation: UnitQuaternion<f64>,
}

/// A simulated hybrid rig (field, metal, trackers, fixed transforms).
/// Cheap to clone (shared, immutable).
#[derive(Debug, Clone)]
pub struct Rig {
    inner: Arc<Inner>,
}

/// Mix the rig's seed, a call's seed and a purpose tag into one RNG seed.
fn mix(a: u64, b: u64, tag: u64) -> u64 {
    let mut x = a ^ b.rotate_left(21) ^ tag.rotate_left(42);
    for k in [a, b, tag] {
        x = x.wrapping_add(k).wrapping_add(0x9E37_79B9_7F4A_7C15);
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
    }
    x
}

const TAG_RIG: u64 = 1;
const TAG_HAND: u64 = 2;
const TAG_NOISE: u64 = 3;
const TAG_GRID: u64 = 4;
const TAG_WITNESS: u64 = 6;

fn gaussian3<R: Rng>(rng: &mut R, sigma: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| sigma * rng.sample::<f64, _>(StandardNormal))
}

fn random_unit<R: Rng>(rng: &mut R) -> Vector3<f64> {
    loop {
        let v = gaussian3(rng, 1.0);
        let n = v.norm();
        if n > 1e-6 {
            return v / n;
        }
    }
}

/// A rigid error of exactly `mm` and `deg`, in random directions.
fn small_error<R: Rng>(rng: &mut R, mm: f64, deg: f64) -> Pose {
    let t = random_unit(rng) * mm;
    let r = UnitQuaternion::from_scaled_axis(random_unit(rng) * deg.to_radians());
    Pose::from_parts(Translation3::from(t), r)
}

/// Perturb a pose by Gaussian noise: `rms_mm` total RMS position, `rms_deg`
/// RMS rotation angle (split evenly over the three axes).
fn noisy<R: Rng>(rng: &mut R, pose: &Pose, rms_mm: f64, rms_deg: f64) -> Pose {
    let dt = gaussian3(rng, rms_mm / 3f64.sqrt());
    let dr = gaussian3(rng, rms_deg.to_radians() / 3f64.sqrt());
    Pose::from_parts(
        Translation3::from(pose.translation.vector + dt),
        UnitQuaternion::from_scaled_axis(dr) * pose.rotation,
    )
}

/// The EM tracker's reading of a receiver at `truth` (noise-free), solved
/// warm from the receiver's previous reading, which it then replaces.
fn solve_reading(
    field: &Field,
    truth: &Pose,
    previous: &mut Option<Pose>,
    hemisphere: &Vector3<f64>,
) -> Option<Pose> {
    let reading = field::solve(&field.coupling(truth), previous.as_ref(), hemisphere)
        .map(|s| s.receiver_in_transmitter);
    *previous = reading;
    reading
}

/// An EM reading with the tracker's noise added.
fn em_noisy<R: Rng>(rng: &mut R, reading: &Pose, o: &SimOptions) -> Pose {
    noisy(
        rng,
        reading,
        o.em_position_noise_rms_mm,
        o.em_orientation_noise_deg,
    )
}

/// Per-call state of the two simulated devices.
struct Session {
    rng: ChaCha8Rng,
    /// The tracker's previous solution (warm start).
    previous: Option<Pose>,
    /// The witness's noise (its own stream, so that a rig with a witness
    /// gives the rod the same readings as one without) and warm start.
    witness_rng: ChaCha8Rng,
    witness_previous: Option<Pose>,
    /// Stylus occlusions generated so far: (start, end) in s.
    occlusions: Vec<(f64, f64)>,
    next_occlusion_s: f64,
}

impl Rig {
    pub fn new(options: &SimOptions) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(options.seed, 0, TAG_RIG));
        let true_setup = Setup {
            transmitter_in_generator_marker: Pose::from_parts(
                Translation3::new(12.0, 45.0, 65.0),
                UnitQuaternion::from_euler_angles(1.5, 0.1, -0.3),
            ),
            receiver_in_stylus_marker: Pose::from_parts(
                Translation3::new(2.0, -5.0, -185.0),
                UnitQuaternion::from_euler_angles(0.2, -0.1, 0.8),
            ),
        };
        let nominal_setup = Setup {
            transmitter_in_generator_marker: true_setup.transmitter_in_generator_marker
                * small_error(&mut rng, options.setup_error_mm, options.setup_error_deg),
            receiver_in_stylus_marker: true_setup.receiver_in_stylus_marker
                * small_error(&mut rng, options.setup_error_mm, options.setup_error_deg),
        };
        let generator_marker_in_camera = Pose::from_parts(
            Translation3::new(180.0, -120.0, -1450.0),
            UnitQuaternion::from_euler_angles(0.35, -0.5, 2.2),
        );
        let em_phase_s = rng.random_range(0.0..1.0) / options.em_rate_hz.max(1e-3);
        let optical_phase_s = rng.random_range(0.0..1.0) / options.optical_rate_hz.max(1e-3);
        let c = Vector3::from(options.volume.centre_mm);
        let hemisphere = if c.norm() > 1e-9 {
            c.normalize()
        } else {
            Vector3::z()
        };
        Self {
            inner: Arc::new(Inner {
                field: Field::with_metal(&options.metal, options.metal_scale),
                free_space: Field::free_space(),
                hemisphere,
                true_setup,
                nominal_setup,
                generator_marker_in_camera,
                em_phase_s,
                optical_phase_s,
                // the rod points down into the volume, receiver axes turned about it
                base_rotation: UnitQuaternion::from_euler_angles(std::f64::consts::PI - 0.15, 0.1, 0.6),
                options: options.clone(),
            }),
        }
    }

    pub fn options(&self) -> &SimOptions {
        &self.inner.options
    }

    /// The fixed transforms as the user calibrated them (with small errors).
    pub fn nominal_setup(&self) -> Setup {
        self.inner.nominal_setup
    }

    /// The true fixed transforms of the rig.
    pub fn true_setup(&self) -> Setup {
        self.inner.true_setup
    }

    /// Where the camera sees the generator's marker (noise-free).
    pub fn generator_marker_in_camera(&self) -> Pose {
        self.inner.generator_marker_in_camera
    }

    /// The EM tracker's noise-free reading of a receiver at
    /// `receiver_in_transmitter`, with the metal (`with_metal`) or without.
    /// None if the tracker's solve fails (far outside its range).
    pub fn reading_noise_free(&self, receiver_in_transmitter: &Pose, with_metal: bool) -> Option<Pose> {
        let field = if with_metal {
            &self.inner.field
        } else {
            &self.inner.free_space
        };
        field::solve(
            &field.coupling(receiver_in_transmitter),
            None,
            &self.inner.hemisphere,
        )
        .map(|s| s.receiver_in_transmitter)
    }

    /// One free-hand calibration sweep; `t_host_s` starts at `t0_s`. The
    /// seed's parity picks the path (even: [`SweepPath::V`], odd:
    /// [`SweepPath::VPrime`]), so two consecutive seeds give the paper's two
    /// sweeps V and V' of the same volume.
    pub fn sweep(&self, pattern: Pattern, speed_mm_s: f64, seed: u64, t0_s: f64) -> Recording {
        self.sweep_with_truth(pattern, speed_mm_s, seed, t0_s).recording
    }

    /// [`Rig::sweep`] with the ground truth of every magnetic sample.
    pub fn sweep_with_truth(
        &self,
        pattern: Pattern,
        speed_mm_s: f64,
        seed: u64,
        t0_s: f64,
    ) -> SimulatedRecording {
        let path = if seed.is_multiple_of(2) {
            SweepPath::V
        } else {
            SweepPath::VPrime
        };
        self.sweep_path(pattern, path, speed_mm_s, seed, t0_s)
    }

    /// One sweep along the given path of `pattern`.
    pub fn sweep_path(
        &self,
        pattern: Pattern,
        path: SweepPath,
        speed_mm_s: f64,
        seed: u64,
        t0_s: f64,
    ) -> SimulatedRecording {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.inner.options.seed, seed, TAG_HAND));
        let motion = self.sweep_motion(&mut rng, (pattern, path), speed_mm_s.max(1.0), t0_s, None, None);
        let t_end = motion.sweep_end_s().unwrap_or(t0_s);
        let mut session = self.session(seed, t0_s);
        self.record(
            &mut session,
            &|t| motion.receiver_in_transmitter(t),
            t0_s,
            t_end,
            true,
        )
    }

    fn sweep_motion(
        &self,
        rng: &mut ChaCha8Rng,
        (pattern, path): (Pattern, SweepPath),
        speed_mm_s: f64,
        t0_s: f64,
        from: Option<Vector3<f64>>,
        hand: Option<Hand>,
    ) -> Motion {
        let o = &self.inner.options;
        let flip = [rng.random_bool(0.5), rng.random_bool(0.5)];
        let shift = rng.random_range(-3.0..3.0);
        let mut corners = match o.sweep_style {
            SweepStyle::Swaying => motion::pattern_corners(pattern, path, &o.volume, flip, shift),
            SweepStyle::Straight => {
                motion::straight_corners(pattern, path, &o.volume, flip, shift, o.straight_pass_z_mm)
            }
        };
        if let Some(p) = from {
            corners.insert(0, p);
        }
        let hand = hand.unwrap_or_else(|| self.sweep_hand(rng));
        let mut path = Path::rounded(&corners, 12.0);
        if pattern != Pattern::A && o.sweep_style == SweepStyle::Straight {
            // a careful operator: no sway, at most a slow small bob
            if o.straight_bob_mm != 0.0 {
                path = path.with_bob(
                    o.straight_bob_mm,
                    rng.random_range(300.0..500.0),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
            }
        } else if pattern != Pattern::A {
            // the hand goes up and down through the slab's thickness as it sweeps
            let amp = 0.7 * 0.5 * o.volume.size_mm[2];
            path = path.with_bob(
                amp,
                rng.random_range(90.0..150.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
            // and sways off the ideal line: a free hand, not a plotter
            path = path.with_sway(
                12.0,
                rng.random_range(140.0..220.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
        }
        Motion::Sweep {
            path,
            speed_mm_s,
            t_start_s: t0_s,
            hand,
        }
    }

    fn sweep_hand(&self, rng: &mut ChaCha8Rng) -> Hand {
        let o = &self.inner.options;
        Hand::random(
            rng,
            self.inner.base_rotation,
            o.max_tilt_deg,
            o.max_roll_deg,
            (0.03, 0.1),
        )
    }

    /// A dedicated latency recording: `MetalFree` is ~40 s of fast varied
    /// motion (median ~175 mm/s, 5% 25, 95% 650 mm/s) with the metal removed;
    /// `InPlace` is ~15 s of quick back-and-forth strokes (+-40-50 mm at
    /// 1.6-2.0 Hz, peaks ~500 mm/s) inside the distorted volume.
    pub fn latency_recording(&self, kind: LatencyKind, seed: u64, t0_s: f64) -> Recording {
        self.latency_recording_with_truth(kind, seed, t0_s).recording
    }

    /// [`Rig::latency_recording`] with the ground truth of every magnetic sample.
    pub fn latency_recording_with_truth(
        &self,
        kind: LatencyKind,
        seed: u64,
        t0_s: f64,
    ) -> SimulatedRecording {
        let o = &self.inner.options;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(o.seed, seed, TAG_HAND));
        let centre = Vector3::from(o.volume.centre_mm);
        let (motion, duration_s, metal) = match kind {
            LatencyKind::MetalFree => {
                let hand = Hand::random(&mut rng, self.inner.base_rotation, 30.0, 25.0, (0.1, 0.3));
                (
                    motion::varied(&mut rng, centre, o.volume.size_mm, hand),
                    o.metal_free_latency_s,
                    false,
                )
            }
            LatencyKind::InPlace => {
                let hand = Hand::random(&mut rng, self.inner.base_rotation, 15.0, 15.0, (0.1, 0.25));
                (
                    motion::strokes(&mut rng, centre, o.volume.size_mm, hand),
                    o.in_place_latency_s,
                    true,
                )
            }
        };
        let mut session = self.session(seed, t0_s);
        self.record(
            &mut session,
            &|t| motion.receiver_in_transmitter(t - t0_s),
            t0_s,
            t0_s + duration_s,
            metal,
        )
    }

    /// The rig step's recording: the rod turned about the transmitter
    /// axes near the transmitter (`SimOptions::rig_centre_mm`) for
    /// `SimOptions::rig_duration_s`, with the metal in place.
    pub fn rig_recording(&self, turns: RigTurns, seed: u64, t0_s: f64) -> Recording {
        self.rig_recording_with_truth(turns, seed, t0_s).recording
    }

    /// [`Rig::rig_recording`] with the ground truth of every magnetic sample.
    pub fn rig_recording_with_truth(&self, turns: RigTurns, seed: u64, t0_s: f64) -> SimulatedRecording {
        let o = &self.inner.options;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(o.seed, seed, TAG_HAND));
        let tilt_deg = match turns {
            RigTurns::All => 5.0,
            RigTurns::One => 2.0,
        };
        let hand = Hand::random(&mut rng, self.inner.base_rotation, tilt_deg, tilt_deg, (0.1, 0.3));
        let motion = motion::turns(
            &mut rng,
            Vector3::from(o.rig_centre_mm),
            turns,
            t0_s,
            o.rig_duration_s,
            hand,
        );
        let mut session = self.session(seed, t0_s);
        self.record(
            &mut session,
            &|t| motion.receiver_in_transmitter(t),
            t0_s,
            t0_s + o.rig_duration_s,
            true,
        )
    }

    /// The rod clamped still at `receiver_in_transmitter` for `duration_s`
    /// (noise statistics, static checks).
    pub fn static_recording(
        &self,
        receiver_in_transmitter: &Pose,
        duration_s: f64,
        seed: u64,
        t0_s: f64,
    ) -> SimulatedRecording {
        let motion = Motion::Still {
            receiver_in_transmitter: *receiver_in_transmitter,
        };
        let mut session = self.session(seed, t0_s);
        self.record(
            &mut session,
            &|t| motion.receiver_in_transmitter(t),
            t0_s,
            t0_s + duration_s,
            true,
        )
    }

    /// Static grid for evaluation: nodes every `spacing_mm` over the target
    /// volume (both faces included, e.g. 11 x 11 x 2 at 20 mm), each at its
    /// own rod orientation (tilts up to `max_tilt_deg`), x fastest.
    pub fn truth_grid(&self, spacing_mm: f64) -> TruthGrid {
        let o = &self.inner.options;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(o.seed, 0, TAG_GRID));
        let spacing = if spacing_mm.is_finite() && spacing_mm > 0.0 {
            spacing_mm
        } else {
            20.0
        };
        let counts = o
            .volume
            .size_mm
            .map(|s| ((s / spacing + 1e-9).floor() as usize + 1).min(10_000));
        let mut grid = TruthGrid {
            measured: Vec::with_capacity(counts.iter().product()),
            truth: Vec::with_capacity(counts.iter().product()),
            failed: 0,
        };
        for iz in 0..counts[2] {
            for iy in 0..counts[1] {
                for ix in 0..counts[0] {
                    let idx = [ix, iy, iz];
                    let p = Vector3::from_fn(|a, _| {
                        let lo = o.volume.centre_mm[a] - 0.5 * o.volume.size_mm[a];
                        // centre the nodes when the size is not a multiple of the spacing
                        let used = spacing * (counts[a] - 1) as f64;
                        lo + 0.5 * (o.volume.size_mm[a] - used) + spacing * idx[a] as f64
                    });
                    let tilt = Vector3::new(
                        rng.random_range(-1.0..1.0) * o.max_tilt_deg.to_radians(),
                        rng.random_range(-1.0..1.0) * o.max_tilt_deg.to_radians(),
                        rng.random_range(-1.0..1.0) * o.max_roll_deg.to_radians(),
                    );
                    let truth = Pose::from_parts(
                        Translation3::from(p),
                        UnitQuaternion::from_scaled_axis(tilt) * self.inner.base_rotation,
                    );
                    let reading = self.reading_noise_free(&truth, true).unwrap_or_else(|| {
                        grid.failed += 1;
                        truth
                    });
                    grid.measured.push(self.static_average(&mut rng, &reading));
                    grid.truth.push(truth);
                }
            }
        }
        grid
    }

    /// Mean of `static_averaging` noisy readings of a static receiver.
    fn static_average(&self, rng: &mut ChaCha8Rng, reading: &Pose) -> Pose {
        let o = &self.inner.options;
        let n = o.static_averaging.max(1);
        let mut t = Vector3::zeros();
        let mut q = Quaternion::new(0.0, 0.0, 0.0, 0.0);
        let q0 = *reading.rotation.quaternion();
        for _ in 0..n {
            let r = noisy(
                rng,
                reading,
                o.em_position_noise_rms_mm,
                o.em_orientation_noise_deg,
            );
            t += r.translation.vector;
            let qi = *r.rotation.quaternion();
            q += if qi.dot(&q0) < 0.0 { -qi } else { qi };
        }
        Pose::from_parts(
            Translation3::from(t / n as f64),
            UnitQuaternion::from_quaternion(q),
        )
    }

    /// Endless time-ordered samples of an operator sweeping with `pattern`
    /// (repeating, alternating the paths V and V' and moving over from the
    /// end of one to the start of the next), for live simulated devices;
    /// `t_host_s` starts at `t0_s`.
    pub fn live(
        &self,
        pattern: Pattern,
        speed_mm_s: f64,
        seed: u64,
        t0_s: f64,
    ) -> Box<dyn Iterator<Item = Sample> + Send> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.inner.options.seed, seed, TAG_HAND));
        Box::new(Live {
            hand: self.sweep_hand(&mut rng),
            rig: self.clone(),
            pattern,
            speed_mm_s: speed_mm_s.max(1.0),
            seed,
            round: 0,
            t_s: t0_s,
            previous: None,
            session: self.session(seed, t0_s),
            buffer: Vec::new(),
            released: 0,
        })
    }

    fn session(&self, seed: u64, t0_s: f64) -> Session {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.inner.options.seed, seed, TAG_NOISE));
        let first = t0_s + self.next_gap(&mut rng);
        Session {
            rng,
            previous: None,
            witness_rng: ChaCha8Rng::seed_from_u64(mix(self.inner.options.seed, seed, TAG_WITNESS)),
            witness_previous: None,
            occlusions: Vec::new(),
            next_occlusion_s: first,
        }
    }

    fn next_gap(&self, rng: &mut ChaCha8Rng) -> f64 {
        let rate = self.inner.options.optical_dropout_rate_hz;
        if rate > 0.0 {
            -(1.0 - rng.random::<f64>()).ln() / rate
        } else {
            f64::INFINITY
        }
    }

    fn jitter(&self, rng: &mut ChaCha8Rng, period_s: f64) -> f64 {
        let sigma = self.inner.options.timestamp_jitter_s;
        if sigma <= 0.0 {
            return 0.0;
        }
        let limit = (3.0 * sigma).min(0.4 * period_s);
        (sigma * rng.sample::<f64, _>(StandardNormal)).clamp(-limit, limit)
    }

    /// Samples of both devices with nominal stamps in `[t_a, t_b)`, sorted by
    /// host time. `motion` gives the true receiver pose at physical time.
    fn record(
        &self,
        session: &mut Session,
        motion: &dyn Fn(f64) -> Pose,
        t_a: f64,
        t_b: f64,
        with_metal: bool,
    ) -> SimulatedRecording {
        let inner = &*self.inner;
        let o = &inner.options;
        let mut samples = Vec::new();
        let mut magnetic_truth = Vec::new();

        // occlusions of the stylus up to t_b
        while session.next_occlusion_s < t_b {
            let [lo, hi] = o.optical_dropout_s;
            let d = if hi > lo {
                session.rng.random_range(lo..hi)
            } else {
                lo
            };
            let start = session.next_occlusion_s;
            session.occlusions.push((start, start + d));
            session.next_occlusion_s = start + d + self.next_gap(&mut session.rng);
        }
        session.occlusions.retain(|&(_, end)| end >= t_a - 1.0);

        // optical frames
        let f_o = o.optical_rate_hz.max(1e-3);
        let period_o = 1.0 / f_o;
        let mut k = ((t_a - inner.optical_phase_s) * f_o).ceil() as i64;
        let g_a = inner.generator_marker_in_camera * inner.true_setup.transmitter_in_generator_marker;
        let stylus_from_receiver = inner.true_setup.receiver_in_stylus_marker.inverse();
        let mut optical: Vec<Sample> = Vec::new();
        loop {
            let tau = inner.optical_phase_s + k as f64 * period_o;
            if tau >= t_b {
                break;
            }
            let t_host = tau + self.jitter(&mut session.rng, period_o);
            let frame = Some(k.max(0) as u64);
            let generator = noisy(
                &mut session.rng,
                &inner.generator_marker_in_camera,
                o.optical_position_noise_rms_mm,
                o.optical_orientation_noise_deg,
            );
            optical.push(Sample {
                device: Device::Optical,
                tool: Tool::Generator,
                t_host_s: t_host,
                valid: true,
                tool_in_device: generator,
                frame,
            });
            let occluded = session.occlusions.iter().any(|&(s, e)| tau >= s && tau < e);
            let stylus_true = g_a * motion(tau) * stylus_from_receiver;
            let stylus = noisy(
                &mut session.rng,
                &stylus_true,
                o.optical_position_noise_rms_mm,
                o.optical_orientation_noise_deg,
            );
            optical.push(Sample {
                device: Device::Optical,
                tool: Tool::Stylus,
                t_host_s: t_host,
                valid: !occluded,
                tool_in_device: if occluded { Pose::identity() } else { stylus },
                frame,
            });
            k += 1;
        }

        // magnetic frames
        let f_m = o.em_rate_hz.max(1e-3);
        let period_m = 1.0 / f_m;
        let field = if with_metal {
            &inner.field
        } else {
            &inner.free_space
        };
        let mut n = ((t_a - inner.em_phase_s) * f_m).ceil() as i64;
        let mut magnetic: Vec<Sample> = Vec::new();
        loop {
            let t_nominal = inner.em_phase_s + n as f64 * period_m;
            if t_nominal >= t_b {
                break;
            }
            let tau = t_nominal - o.latency_s - o.drift_ppm * 1e-6 * t_nominal;
            let truth = motion(tau);
            let reading = solve_reading(field, &truth, &mut session.previous, &inner.hemisphere);
            let flagged = session.rng.random::<f64>() < o.em_invalid_fraction;
            let measured = reading.map(|r| em_noisy(&mut session.rng, &r, o));
            let t_host = t_nominal + self.jitter(&mut session.rng, period_m);
            let valid = !flagged && measured.is_some();
            magnetic.push(Sample {
                device: Device::Magnetic,
                tool: Tool::Receiver,
                t_host_s: t_host,
                valid,
                tool_in_device: if valid {
                    measured.unwrap_or(truth)
                } else {
                    Pose::identity()
                },
                frame: Some(n.max(0) as u64),
            });
            magnetic_truth.push(MagneticTruth {
                t_host_s: t_host,
                t_physical_s: tau,
                receiver_in_transmitter: truth,
                reading_noise_free: reading.unwrap_or(truth),
            });
            if let Some(w) = o.witness_mm {
                let truth = Pose::from_parts(Translation3::new(w[0], w[1], w[2]), inner.base_rotation);
                let reading = solve_reading(field, &truth, &mut session.witness_previous, &inner.hemisphere);
                let measured = reading.map(|r| em_noisy(&mut session.witness_rng, &r, o));
                magnetic.push(Sample {
                    device: Device::Magnetic,
                    tool: Tool::Witness,
                    t_host_s: t_host,
                    valid: measured.is_some(),
                    tool_in_device: measured.unwrap_or(Pose::identity()),
                    frame: Some(n.max(0) as u64),
                });
            }
            n += 1;
        }

        // merge by host time (each stream is already in time order)
        samples.reserve(optical.len() + magnetic.len());
        let (mut i, mut j) = (0, 0);
        while i < optical.len() || j < magnetic.len() {
            let take_optical =
                j >= magnetic.len() || (i < optical.len() && optical[i].t_host_s <= magnetic[j].t_host_s);
            if take_optical {
                samples.push(optical[i].clone());
                i += 1;
            } else {
                samples.push(magnetic[j].clone());
                j += 1;
            }
        }
        SimulatedRecording {
            recording: Recording { samples },
            magnetic_truth,
        }
    }
}

/// The endless operator of [`Rig::live`].
struct Live {
    rig: Rig,
    hand: Hand,
    pattern: Pattern,
    speed_mm_s: f64,
    seed: u64,
    round: u64,
    t_s: f64,
    previous: Option<Motion>,
    session: Session,
    /// Generated samples, sorted by host time; those before `released` are out.
    buffer: Vec<Sample>,
    released: usize,
}

impl Live {
    /// Generate the next round: one sweep, starting where the last one ended.
    fn generate(&mut self) {
        let path = if self.round.is_multiple_of(2) {
            SweepPath::V
        } else {
            SweepPath::VPrime
        };
        let o = &self.rig.inner.options;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(o.seed, self.seed ^ (self.round << 32), TAG_HAND));
        let from = match &self.previous {
            Some(Motion::Sweep { path, .. }) => Some(path.end()),
            _ => None,
        };
        let motion = self.rig.sweep_motion(
            &mut rng,
            (self.pattern, path),
            self.speed_mm_s,
            self.t_s,
            from,
            Some(self.hand.clone()),
        );
        let t_end = motion.sweep_end_s().unwrap_or(self.t_s + 1.0).max(self.t_s + 0.1);
        let t_start = self.t_s;
        let previous = self.previous.take();
        // EM samples show a moment slightly in the past: take it from the
        // previous round's motion while that was still going on.
        let both = |t: f64| match &previous {
            Some(p) if t < t_start => p.receiver_in_transmitter(t),
            _ => motion.receiver_in_transmitter(t),
        };
        let rec = self.rig.record(&mut self.session, &both, t_start, t_end, true);
        self.buffer.drain(..self.released);
        self.buffer.extend(rec.recording.samples);
        self.buffer.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
        self.released = 0;
        self.previous = Some(motion);
        self.t_s = t_end;
        self.round += 1;
    }
}

impl Iterator for Live {
    type Item = Sample;
    fn next(&mut self) -> Option<Sample> {
        loop {
            // samples near the end of a round may still be overtaken (jitter)
            // by the next round's: hold them back until that round exists
            if let Some(s) = self.buffer.get(self.released)
                && s.t_host_s < self.t_s - 0.05
            {
                self.released += 1;
                return Some(s.clone());
            }
            self.generate();
        }
    }
}
