//! Set-up step: choose the trackers (simulated rig by default, or a
//! recording replayed as if live), load or enter the two fixed transforms,
//! set the target volume, and see the live status of each device.

use super::{AppConfig, EmcalApp, SaveDialog, Source, widgets};
use crate::app::wizard::Action;
use crate::core::coverage::TargetVolume;
use crate::core::hybrid::{Setup, SetupUncertainty};
use crate::core::pose::{Pose, pose_from_parts, pose_to_parts};
use crate::core::sample::{Device, Tool};
use crate::devices::sim::{FieldKind, Pattern, SweepStyle};
use egui::RichText;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What reading a set-up file gives: the transforms and, when the file
/// has it, how well they are known.
type SetupFileRead = Result<(Setup, Option<SetupUncertainty>), String>;

/// What the operator has typed on the set-up screen.
pub struct SetupForm {
    pub source: Source,
    pub replay_path: String,
    /// Device specs and tool definitions for real trackers.
    pub magnetic_spec: String,
    pub optical_spec: String,
    pub rom_files: String,
    pub pattern: Pattern,
    pub speed_mm_s: f64,
    /// How the simulated operator sweeps, and the simulated metal.
    pub style: SweepStyle,
    pub field: FieldKind,
    pub setup_path: String,
    /// `tx, ty, tz, qw, qx, qy, qz` of the transmitter in the generator marker.
    pub transmitter_in_generator_marker: String,
    /// Same for the receiver in the stylus marker.
    pub receiver_in_stylus_marker: String,
    /// True until the operator edits the transforms (then a reconnect keeps them).
    pub transforms_untouched: bool,
    pub volume_centre_mm: [f64; 3],
    pub volume_size_mm: [f64; 3],
    pub error: Option<String>,
    /// Serial ports found (listed when "Real trackers" is chosen).
    pub ports: Option<Vec<String>>,
    /// The setup file being read (off the UI thread).
    loading_setup: Option<super::background::Background<SetupFileRead>>,
    /// The transforms' text as a set-up file filled them in, with how well
    /// that file said they are known: it holds while the text is unedited.
    loaded_uncertainty: Option<(String, String, SetupUncertainty)>,
    /// A file dialog open for one of the path fields.
    browsing: Option<(PathField, super::background::Background<Option<PathBuf>>)>,
}

/// What the simulated rig simulates (set-up's choices).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimChoice {
    pub pattern: Pattern,
    pub speed_mm_s: f64,
    pub style: SweepStyle,
    pub field: FieldKind,
}

/// The set-up fields a file dialog can fill.
#[derive(Debug, Clone, Copy, PartialEq)]
enum PathField {
    Recording,
    SetupFile,
    ToolDefinition,
}

impl PathField {
    fn what(self) -> &'static str {
        match self {
            PathField::Recording => "recording",
            PathField::SetupFile => "setup file",
            PathField::ToolDefinition => "tool definition",
        }
    }

    fn extensions(self) -> &'static [&'static str] {
        match self {
            PathField::Recording => &["csv"],
            PathField::SetupFile => &["json"],
            PathField::ToolDefinition => &["rom"],
        }
    }
}

fn pose_text(p: &Pose) -> String {
    let (t, q) = pose_to_parts(p);
    format!(
        "{:.3}, {:.3}, {:.3}, {:.6}, {:.6}, {:.6}, {:.6}",
        t[0], t[1], t[2], q[0], q[1], q[2], q[3]
    )
}

fn parse_pose(what: &str, text: &str) -> Result<Pose, String> {
    let v: Result<Vec<f64>, _> = text
        .split([',', ' ', ';'])
        .filter(|s| !s.is_empty())
        .map(str::parse)
        .collect();
    let v = v.map_err(|_| format!("{what}: not a list of numbers"))?;
    let [tx, ty, tz, qw, qx, qy, qz] = v[..] else {
        return Err(format!(
            "{what}: expected 7 numbers (x, y, z in mm, then qw, qx, qy, qz), got {}",
            v.len()
        ));
    };
    pose_from_parts([tx, ty, tz], [qw, qx, qy, qz]).map_err(|e| format!("{what}: {e}"))
}

impl SetupForm {
    pub fn new(config: &AppConfig) -> Self {
        let v = TargetVolume::paper_size_at(TargetVolume::NOMINAL_CENTRE_MM);
        Self {
            source: Source::Simulated,
            replay_path: String::new(),
            magnetic_spec: String::new(),
            optical_spec: String::new(),
            rom_files: String::new(),
            pattern: config.pattern,
            speed_mm_s: config.speed_mm_s,
            style: SweepStyle::default(),
            field: FieldKind::default(),
            setup_path: String::new(),
            transmitter_in_generator_marker: pose_text(&Pose::identity()),
            receiver_in_stylus_marker: pose_text(&Pose::identity()),
            transforms_untouched: true,
            volume_centre_mm: v.centre_mm,
            volume_size_mm: v.size_mm,
            error: None,
            ports: None,
            loading_setup: None,
            loaded_uncertainty: None,
            browsing: None,
        }
    }

    pub fn fill_transforms(&mut self, s: &Setup) {
        self.transmitter_in_generator_marker = pose_text(&s.transmitter_in_generator_marker);
        self.receiver_in_stylus_marker = pose_text(&s.receiver_in_stylus_marker);
    }

    /// The simulation as chosen on the form.
    pub fn sim_choice(&self) -> SimChoice {
        SimChoice {
            pattern: self.pattern,
            speed_mm_s: self.speed_mm_s,
            style: self.style,
            field: self.field,
        }
    }

    /// A "Browse…" button for `field` (a file dialog on a worker thread);
    /// the picked path lands in the field when the dialog closes.
    fn browse_button(&mut self, ui: &mut egui::Ui, field: PathField, dialog: &Arc<dyn SaveDialog>) {
        let open = self.browsing.is_some();
        if !ui.add_enabled(!open, egui::Button::new("Browse…")).clicked() {
            return;
        }
        let dialog = dialog.clone();
        let current = match field {
            PathField::Recording => self.replay_path.clone(),
            PathField::SetupFile => self.setup_path.clone(),
            PathField::ToolDefinition => String::new(),
        };
        let start = Path::new(current.trim()).parent().map(Path::to_path_buf);
        let job = super::background::Background::spawn(
            ui.ctx(),
            format!("choosing a {}", field.what()),
            move || dialog.pick_open(field.what(), field.extensions(), start.as_deref()),
        );
        match job {
            Ok(job) => self.browsing = Some((field, job)),
            Err(e) => self.error = Some(e),
        }
    }

    /// Put a picked path into its field (a setup file is read at once).
    fn poll_browse(&mut self, ctx: &egui::Context) {
        let Some(result) = self.browsing.as_ref().and_then(|(_, job)| job.poll()) else {
            return;
        };
        let Some((field, _)) = self.browsing.take() else {
            return;
        };
        let Ok(Some(path)) = result else {
            return;
        };
        let text = path.display().to_string();
        match field {
            PathField::Recording => {
                self.replay_path = text;
                self.source = Source::Replay(path);
            }
            PathField::SetupFile => {
                self.setup_path = text;
                self.load_setup_file(ctx);
            }
            PathField::ToolDefinition => {
                let rest = self.rom_files.trim();
                self.rom_files = if rest.is_empty() {
                    text
                } else {
                    format!("{rest}, {text}")
                };
            }
        }
    }

    /// Read the setup file named in its field, on a worker thread.
    fn load_setup_file(&mut self, ctx: &egui::Context) {
        let path = PathBuf::from(self.setup_path.trim());
        let job =
            super::background::Background::spawn(ctx, format!("reading {}", path.display()), move || {
                crate::io::setup::read_setup_with_uncertainty(&path).map_err(|e| e.to_string())
            });
        match job {
            Ok(job) => self.loading_setup = Some(job),
            Err(e) => self.error = Some(e),
        }
    }

    /// Take the setup file's transforms once it has been read.
    fn poll_setup_file(&mut self) {
        let Some(result) = self.loading_setup.as_ref().and_then(|job| job.poll()) else {
            return;
        };
        self.loading_setup = None;
        match result.and_then(|r| r) {
            Ok((s, uncertainty)) => {
                self.fill_transforms(&s);
                self.loaded_uncertainty = uncertainty.map(|u| {
                    (
                        self.transmitter_in_generator_marker.clone(),
                        self.receiver_in_stylus_marker.clone(),
                        u,
                    )
                });
                self.transforms_untouched = false;
                self.error = None;
            }
            Err(e) => self.error = Some(e),
        }
    }

    /// How well the transforms on the form are known: what the set-up file
    /// they came from said, while they are as it filled them in.
    pub fn uncertainty(&self) -> Option<SetupUncertainty> {
        self.loaded_uncertainty.as_ref().and_then(|(tx, rx, u)| {
            (*tx == self.transmitter_in_generator_marker && *rx == self.receiver_in_stylus_marker)
                .then_some(*u)
        })
    }

    pub fn fill_volume(&mut self, v: &TargetVolume) {
        self.volume_centre_mm = v.centre_mm;
        self.volume_size_mm = v.size_mm;
    }

    /// The transforms and volume as typed, or what is wrong with them.
    /// (How well they are known: [`Self::uncertainty`].)
    pub fn parse(&self) -> Result<(Setup, TargetVolume), String> {
        let setup = Setup {
            transmitter_in_generator_marker: parse_pose(
                "transmitter in generator marker",
                &self.transmitter_in_generator_marker,
            )?,
            receiver_in_stylus_marker: parse_pose(
                "receiver in stylus marker",
                &self.receiver_in_stylus_marker,
            )?,
        };
        if self.volume_size_mm.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || self.volume_centre_mm.iter().any(|c| !c.is_finite())
        {
            return Err("the target volume needs a finite centre and positive sizes".into());
        }
        Ok((
            setup,
            TargetVolume {
                centre_mm: self.volume_centre_mm,
                size_mm: self.volume_size_mm,
            },
        ))
    }
}

/// The device source the form states now (what Connect would open).
pub(super) fn form_source(f: &SetupForm) -> Source {
    match &f.source {
        Source::Simulated => Source::Simulated,
        Source::Replay(_) => Source::Replay(f.replay_path.trim().into()),
        Source::Devices { .. } => real_source(f),
    }
}

/// Serial ports on this machine, as `emcal devices` lists them.
fn serial_ports() -> Vec<String> {
    serialport::available_ports()
        .map(|v| v.into_iter().map(|p| p.port_name).collect())
        .unwrap_or_default()
}

/// The real-tracker choice as the form states it now.
fn real_source(f: &SetupForm) -> Source {
    Source::Devices {
        magnetic: f.magnetic_spec.trim().to_string(),
        optical: f.optical_spec.trim().to_string(),
        roms: f
            .rom_files
            .split(',')
            .map(|r| r.trim().to_string())
            .filter(|r| !r.is_empty())
            .collect(),
    }
}

fn style_text(s: SweepStyle) -> &'static str {
    match s {
        SweepStyle::Swaying => "free hand, swaying",
        SweepStyle::Straight => "straight passes",
    }
}

fn field_text(k: FieldKind) -> &'static str {
    match k {
        FieldKind::Default => "a plate to the side",
        FieldKind::Harder => "a nearer plate and an object by a corner",
    }
}

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    ui.heading("Set up the trackers");
    ui.add_space(6.0);
    let ctx = ui.ctx().clone();
    let dialog = app.config.dialog.clone();
    app.setup.poll_browse(&ctx);
    let mut connect = None;
    ui.columns(2, |cols| {
        let ui = &mut cols[0];
        ui.label(RichText::new("Trackers").strong().size(20.0));
        let f = &mut app.setup;
        let sim = matches!(f.source, Source::Simulated);
        let replay = matches!(f.source, Source::Replay(_));
        let real = matches!(f.source, Source::Devices { .. });
        if ui.radio(sim, "Simulated hybrid rig").clicked() {
            f.source = Source::Simulated;
        }
        if ui.radio(replay, "Replay a recording file").clicked() {
            f.source = Source::Replay(f.replay_path.clone().into());
        }
        if ui.radio(real, "Real trackers (serial or OpenIGTLink)").clicked() {
            f.source = real_source(f);
        }
        if real {
            let ports = f.ports.get_or_insert_with(serial_ports).clone();
            ui.horizontal_wrapped(|ui| {
                ui.label("Serial ports:");
                if ports.is_empty() {
                    ui.label(RichText::new("none found").weak());
                }
                for p in &ports {
                    ui.label(RichText::new(p).monospace());
                }
                if ui.button("Refresh").clicked() {
                    f.ports = Some(serial_ports());
                }
            });
            for (label, text, hint) in [
                (
                    "Magnetic tracker",
                    &mut f.magnetic_spec,
                    "fob:/dev/ttyUSB0, ndi:/dev/ttyUSB0 (Aurora), igtl:host:18944",
                ),
                (
                    "Optical tracker",
                    &mut f.optical_spec,
                    "ndi:/dev/ttyUSB1, igtl:host:18944",
                ),
                (
                    "Tool definitions",
                    &mut f.rom_files,
                    "stylus=stylus.rom, generator=generator.rom",
                ),
            ] {
                ui.horizontal(|ui| {
                    let l = ui.label(label);
                    ui.add(egui::TextEdit::singleline(text).desired_width(ui.available_width()))
                        .labelled_by(l.id);
                });
                // the examples in full, below the field (a hint inside it is cut off)
                ui.label(RichText::new(format!("e.g. {hint}")).weak().size(14.0));
            }
            ui.horizontal(|ui| {
                ui.label("Add a tool definition file");
                f.browse_button(ui, PathField::ToolDefinition, &dialog);
            });
        } else if sim {
            ui.horizontal(|ui| {
                let l = ui.label("Sweep pattern");
                egui::ComboBox::from_id_salt("pattern")
                    .selected_text(format!("{:?}", f.pattern))
                    .show_ui(ui, |ui| {
                        for p in [Pattern::A, Pattern::B, Pattern::C, Pattern::D, Pattern::E] {
                            ui.selectable_value(&mut f.pattern, p, format!("{p:?}"));
                        }
                    })
                    .response
                    .labelled_by(l.id);
            });
            ui.horizontal(|ui| {
                let l = ui.label("Sweep style");
                egui::ComboBox::from_id_salt("style")
                    .selected_text(style_text(f.style))
                    .show_ui(ui, |ui| {
                        for s in [SweepStyle::Swaying, SweepStyle::Straight] {
                            ui.selectable_value(&mut f.style, s, style_text(s));
                        }
                    })
                    .response
                    .labelled_by(l.id);
            });
            ui.horizontal(|ui| {
                let l = ui.label("Metal");
                egui::ComboBox::from_id_salt("field")
                    .selected_text(field_text(f.field))
                    .show_ui(ui, |ui| {
                        for k in [FieldKind::Default, FieldKind::Harder] {
                            ui.selectable_value(&mut f.field, k, field_text(k));
                        }
                    })
                    .response
                    .labelled_by(l.id);
            });
            ui.horizontal(|ui| {
                let l = ui.label("Hand speed");
                ui.add(
                    egui::DragValue::new(&mut f.speed_mm_s)
                        .range(5.0..=300.0)
                        .suffix(" mm/s"),
                )
                .labelled_by(l.id);
            });
        } else {
            ui.horizontal(|ui| {
                let l = ui.label("Recording file");
                ui.add(egui::TextEdit::singleline(&mut f.replay_path).desired_width(320.0))
                    .labelled_by(l.id);
                f.browse_button(ui, PathField::Recording, &dialog);
            });
        }
        let chosen = form_source(f);
        let sim_changed = chosen == Source::Simulated && app.connected_sim != Some(f.sim_choice());
        let stale = app.connected.as_ref() != Some(&chosen) || sim_changed;
        ui.horizontal(|ui| {
            let text = RichText::new("Connect").size(if stale { 22.0 } else { 17.0 });
            if ui.button(text).clicked() {
                connect = Some(chosen.clone());
            }
            if stale {
                ui.label(
                    RichText::new("press Connect to use this choice")
                        .color(widgets::AMBER)
                        .strong(),
                );
            }
        });
        let now = match &app.connected {
            Some(Source::Simulated) => "Streaming from: the simulated hybrid rig".to_string(),
            Some(Source::Replay(p)) => format!("Streaming from: a replay of {}", p.display()),
            Some(Source::Devices {
                magnetic, optical, ..
            }) => format!("Streaming from: real trackers ({magnetic} {optical})"),
            None => "Not connected".to_string(),
        };
        ui.label(RichText::new(now).size(19.0).strong());
        if let Some((_, what)) = app.loading() {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(format!("{what}…"));
            });
        }
        if let Some(e) = &app.source_error {
            ui.label(RichText::new(e).color(widgets::RED));
        }
        ui.add_space(10.0);
        ui.label(RichText::new("Live status").strong().size(20.0));
        if let Some(w) = app.wizard() {
            for d in &w.devices {
                let state = match &d.closed {
                    Some(why) => format!("stopped: {why}"),
                    None if d.status.connected => format!("connected, {}", d.status.message),
                    None => "connecting".into(),
                };
                ui.label(format!("{}: {state}", d.name));
            }
            egui::Grid::new("device-status").striped(true).show(ui, |ui| {
                ui.label(RichText::new("Device").strong());
                ui.label(RichText::new("Rate").strong());
                ui.label(RichText::new("Tools").strong());
                ui.end_row();
                for (device, tools) in [
                    (Device::Magnetic, &[Tool::Receiver, Tool::Witness][..]),
                    (Device::Optical, &[Tool::Generator, Tool::Stylus][..]),
                ] {
                    ui.label(device.as_str());
                    ui.label(format!("{:.0} Hz", w.liveness.rate_hz(device)));
                    let t: Vec<String> = tools
                        .iter()
                        // the witness is optional: listed once its device reports it
                        .filter(|&&t| t != Tool::Witness || w.liveness.reported(t))
                        .map(|&t| {
                            format!(
                                "{} {}",
                                t.as_str(),
                                if w.liveness.visible(t) {
                                    "visible"
                                } else {
                                    "missing"
                                }
                            )
                        })
                        .collect();
                    ui.label(t.join(", "));
                    ui.end_row();
                }
            });
        }

        let ui = &mut cols[1];
        let f = &mut app.setup;
        ui.label(RichText::new("Fixed transforms").strong().size(20.0));
        ui.horizontal(|ui| {
            let l = ui.label("Setup file");
            ui.add(egui::TextEdit::singleline(&mut f.setup_path).desired_width(260.0))
                .labelled_by(l.id);
            f.poll_setup_file();
            if f.loading_setup.is_some() {
                ui.spinner();
            } else if ui.button("Load").clicked() {
                f.load_setup_file(&ctx);
            }
            f.browse_button(ui, PathField::SetupFile, &dialog);
        });
        ui.label(RichText::new("x, y, z (mm), qw, qx, qy, qz").weak());
        let l = ui.label("Transmitter in generator marker");
        if ui
            .add(
                egui::TextEdit::singleline(&mut f.transmitter_in_generator_marker)
                    .desired_width(f32::INFINITY),
            )
            .labelled_by(l.id)
            .changed()
        {
            f.transforms_untouched = false;
        }
        let l = ui.label("Receiver in stylus marker");
        if ui
            .add(egui::TextEdit::singleline(&mut f.receiver_in_stylus_marker).desired_width(f32::INFINITY))
            .labelled_by(l.id)
            .changed()
        {
            f.transforms_untouched = false;
        }
        ui.add_space(10.0);
        ui.label(
            RichText::new("Target volume (transmitter frame)")
                .strong()
                .size(20.0),
        );
        egui::Grid::new("volume").show(ui, |ui| {
            for (name, values) in [
                ("Centre", &mut f.volume_centre_mm),
                ("Size", &mut f.volume_size_mm),
            ] {
                let l = ui.label(name);
                for (axis, v) in ["x", "y", "z"].iter().zip(values.iter_mut()) {
                    ui.add(
                        egui::DragValue::new(v)
                            .speed(1.0)
                            .prefix(format!("{axis} "))
                            .suffix(" mm"),
                    )
                    .labelled_by(l.id);
                }
                ui.end_row();
            }
        });
        if let Some(e) = &f.error {
            ui.label(RichText::new(e).color(widgets::RED));
        }
        ui.add_space(14.0);
        if ui.button(RichText::new("Continue").size(24.0)).clicked() && app.setup_continue(&ctx) {
            app.act(Action::Continue);
        }
        ui.label(RichText::new("Enter: continue").weak());
    });
    if let Some(src) = connect {
        app.connect(&ctx, src);
    }
}
