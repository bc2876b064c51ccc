//! Stale-calibration scenarios: the simulated world changed after the
//! calibration, as in the operating room (issue 11, item 5). A changed
//! [`Rig`] keeps everything the user calibrated (nominal set-up, clocks,
//! noise, sample grids) and changes one thing in the world:
//!
//! - [`WorldChange::PlateMoved`]: the metal plate, with the ferromagnetic
//!   lump at its edge, moves [`PLATE_MOVE_MM`] along its normal, towards or
//!   away from the volume (the seed picks);
//! - [`WorldChange::MetalAdded`]: a ferromagnetic object (a cart, an
//!   instrument tray) appears beside the volume: an induced dipole of
//!   polarisability [`OBJECT_POLARISABILITY`], [`OBJECT_GAP_MM`] outside
//!   one of its four sides (the seed picks side, place along it and height);
//! - [`WorldChange::TransmitterShifted`]: the transmitter slips
//!   [`TRANSMITTER_SHIFT_MM`] in its mount (random direction) while its
//!   optical marker stays: the true `transmitter_in_generator_marker`
//!   changes, and the metal, fixed in the room, moves by the opposite
//!   amount in the transmitter's frame.
//!
//! [`Rig::live_changing`] is the operator sweeping on while the world
//! changes at a given time; [`Rig::change_on_grid`] measures how much a
//! change moves the EM-against-optical error over the target volume.

use super::{Inner, Pattern, Rig, mix, random_unit};
use crate::core::pose::Pose;
use crate::core::sample::Sample;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// How far [`WorldChange::PlateMoved`] moves the plate (mm).
pub const PLATE_MOVE_MM: f64 = 20.0;
/// How far [`WorldChange::TransmitterShifted`] moves the transmitter (mm).
pub const TRANSMITTER_SHIFT_MM: f64 = 2.0;
/// Polarisability of the object of [`WorldChange::MetalAdded`] along x, y,
/// z (units of (100 mm)^3, as [`super::MetalGeometry`]); comparable with the
/// harder field's corner object.
pub const OBJECT_POLARISABILITY: [f64; 3] = [0.2, 0.2, 0.25];
/// Distance of that object outside the side of the target volume (mm, range).
pub const OBJECT_GAP_MM: [f64; 2] = [50.0, 100.0];

/// What changed in the world after the calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum WorldChange {
    /// The plate moved [`PLATE_MOVE_MM`] along its normal.
    PlateMoved,
    /// A metal object appeared beside the volume.
    MetalAdded,
    /// The transmitter slipped [`TRANSMITTER_SHIFT_MM`] in its mount.
    TransmitterShifted,
}

impl WorldChange {
    pub const ALL: [WorldChange; 3] = [
        WorldChange::PlateMoved,
        WorldChange::MetalAdded,
        WorldChange::TransmitterShifted,
    ];

    pub fn label(self) -> &'static str {
        match self {
            WorldChange::PlateMoved => "plate moved 20 mm",
            WorldChange::MetalAdded => "metal object added",
            WorldChange::TransmitterShifted => "transmitter shifted 2 mm",
        }
    }
}

const TAG_CHANGE: u64 = 5;

impl Rig {
    /// This rig after `change` (drawn with `seed`): same nominal set-up,
    /// clocks, noise and sample grids; see the module doc for each change.
    pub fn changed(&self, change: WorldChange, seed: u64) -> Rig {
        let inner = &*self.inner;
        let o = &inner.options;
        let mut rng = ChaCha8Rng::seed_from_u64(mix(o.seed, seed, TAG_CHANGE));
        let mut options = o.clone();
        let mut true_setup = inner.true_setup;
        let mut extra_object = None;
        match change {
            WorldChange::PlateMoved => {
                let n = Vector3::from(o.metal.plate_normal).normalize();
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let d = n * (sign * PLATE_MOVE_MM);
                options.metal.plate_point_mm = add(o.metal.plate_point_mm, d);
                options.metal.induced_point_mm = add(o.metal.induced_point_mm, d);
            }
            WorldChange::MetalAdded => {
                let v = &o.volume;
                let side = rng.random_range(0..4u8);
                let gap = rng.random_range(OBJECT_GAP_MM[0]..OBJECT_GAP_MM[1]);
                let along = rng.random_range(-0.8..0.8);
                let (axis, other, sign) = match side {
                    0 => (0, 1, 1.0),
                    1 => (0, 1, -1.0),
                    2 => (1, 0, 1.0),
                    _ => (1, 0, -1.0),
                };
                let mut p = v.centre_mm;
                p[axis] += sign * (0.5 * v.size_mm[axis] + gap);
                p[other] += along * 0.5 * v.size_mm[other];
                p[2] += rng.random_range(-10.0..40.0);
                extra_object = Some(p);
            }
            WorldChange::TransmitterShifted => {
                let d = random_unit(&mut rng) * TRANSMITTER_SHIFT_MM;
                true_setup.transmitter_in_generator_marker *=
                    Pose::from_parts(Translation3::from(d), UnitQuaternion::identity());
                // the metal stays in the room: in the moved transmitter's frame
                // it sits at -d
                options.metal.plate_point_mm = add(o.metal.plate_point_mm, -d);
                options.metal.induced_point_mm = add(o.metal.induced_point_mm, -d);
                // and so does the table with the witness on it
                options.witness_mm = o.witness_mm.map(|w| add(w, -d));
            }
        }
        let mut field = super::Field::with_metal(&options.metal, options.metal_scale);
        if let Some(p) = extra_object {
            field = field.with_object(p, OBJECT_POLARISABILITY);
        }
        Rig {
            inner: Arc::new(Inner {
                options,
                field,
                free_space: inner.free_space.clone(),
                hemisphere: inner.hemisphere,
                true_setup,
                nominal_setup: inner.nominal_setup,
                generator_marker_in_camera: inner.generator_marker_in_camera,
                em_phase_s: inner.em_phase_s,
                optical_phase_s: inner.optical_phase_s,
                base_rotation: inner.base_rotation,
            }),
        }
    }

    /// The endless operator of [`Rig::live`] (same motion and noise for the
    /// same seed), with the world of this rig before `t_change_s` (host
    /// time) and that of `after` from then on.
    pub fn live_changing(
        &self,
        after: &Rig,
        t_change_s: f64,
        pattern: Pattern,
        speed_mm_s: f64,
        seed: u64,
        t0_s: f64,
    ) -> impl Iterator<Item = Sample> + Send + use<> {
        let before = self
            .live(pattern, speed_mm_s, seed, t0_s)
            .take_while(move |s| s.t_host_s < t_change_s);
        let later = after
            .live(pattern, speed_mm_s, seed, t0_s)
            .skip_while(move |s| s.t_host_s < t_change_s);
        before.chain(later)
    }

    /// How much the world of `after` moves the error a user sees (EM
    /// reading minus the optical truth through the nominal set-up, noise
    /// free) at each node of the target volume's grid every `spacing_mm`:
    /// |change| in mm, per node whose reading exists in both worlds.
    pub fn change_on_grid(&self, after: &Rig, spacing_mm: f64) -> Vec<f64> {
        let grid = self.truth_grid_positions(spacing_mm);
        // what the optical chain reports for a receiver truly at P in the
        // moved transmitter's frame, in the frame the user calibrated
        let seen = self.inner.true_setup.transmitter_in_generator_marker.inverse()
            * after.inner.true_setup.transmitter_in_generator_marker;
        grid.iter()
            .filter_map(|p| {
                let truth = Pose::from_parts(Translation3::from(*p), self.inner.base_rotation);
                let a = self.reading_noise_free(&truth, true)?;
                let b = after.reading_noise_free(&truth, true)?;
                let before = a.translation.vector - truth.translation.vector;
                let now = b.translation.vector - (seen * truth).translation.vector;
                Some((now - before).norm())
            })
            .collect()
    }

    fn truth_grid_positions(&self, spacing_mm: f64) -> Vec<Vector3<f64>> {
        let v = &self.inner.options.volume;
        let n = v
            .size_mm
            .map(|s| ((s / spacing_mm.max(1.0)).floor() as usize + 1).min(1000));
        let mut out = Vec::new();
        for iz in 0..n[2] {
            for iy in 0..n[1] {
                for ix in 0..n[0] {
                    let idx = [ix, iy, iz];
                    out.push(Vector3::from_fn(|a, _| {
                        let used = spacing_mm * (n[a] - 1) as f64;
                        v.centre_mm[a] - 0.5 * used + spacing_mm * idx[a] as f64
                    }));
                }
            }
        }
        out
    }
}

fn add(p: [f64; 3], d: Vector3<f64>) -> [f64; 3] {
    [p[0] + d.x, p[1] + d.y, p[2] + d.z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::devices::sim::SimOptions;

    #[test]
    fn each_change_moves_the_error_and_keeps_what_the_user_calibrated() {
        let rig = Rig::new(&SimOptions::default());
        for change in WorldChange::ALL {
            let after = rig.changed(change, 3);
            assert_eq!(after.nominal_setup(), rig.nominal_setup());
            let d = rig.change_on_grid(&after, 20.0);
            assert_eq!(d.len(), 11 * 11 * 2, "{change:?}");
            let mean = d.iter().sum::<f64>() / d.len() as f64;
            assert!(mean > 0.5, "{change:?}: mean change {mean} mm");
        }
        // the shift: ~2 mm everywhere, plus what the metal's relative move
        // does near the plate
        let mut d = rig.change_on_grid(&rig.changed(WorldChange::TransmitterShifted, 3), 20.0);
        d.sort_by(f64::total_cmp);
        let median = d[d.len() / 2];
        assert!(d[0] > 1.5 && (median - TRANSMITTER_SHIFT_MM).abs() < 0.6, "{d:?}");
        // no change at all: the same rig
        assert!(rig.change_on_grid(&rig, 20.0).iter().all(|v| *v < 1e-9));
    }

    #[test]
    fn the_live_stream_switches_worlds_at_the_given_time_without_a_jump_in_motion() {
        let rig = Rig::new(&SimOptions::noise_free());
        let after = rig.changed(WorldChange::TransmitterShifted, 1);
        let a: Vec<Sample> = rig
            .live(Pattern::C, 40.0, 4, 0.0)
            .take_while(|s| s.t_host_s < 6.0)
            .collect();
        let b: Vec<Sample> = rig
            .live_changing(&after, 3.0, Pattern::C, 40.0, 4, 0.0)
            .take_while(|s| s.t_host_s < 6.0)
            .collect();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!((x.tool, x.t_host_s), (y.tool, y.t_host_s));
            let d = (x.tool_in_device.translation.vector - y.tool_in_device.translation.vector).norm();
            if x.t_host_s < 3.0 {
                assert!(d < 1e-9);
            } else if x.tool == crate::core::sample::Tool::Stylus {
                // the optical marker sees the receiver move with the transmitter
                assert!((d - TRANSMITTER_SHIFT_MM).abs() < 0.2, "{d}");
            }
        }
    }
}
