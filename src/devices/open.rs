//! Device spec strings (`ndi:/dev/ttyUSB1`, `fob:/dev/ttyUSB0`,
//! `igtl:host:port`) parsed and opened as [`Tracker`]s, for `emcal record`
//! and the wizard's set-up step.
//!
//! Syntax: `KIND:ADDRESS[?key=value&...]`. NDI keys: `baud` (rate after
//! `COMM`, default 115200), `reply` (`bx`, the default, or `tx`) and, for
//! an Aurora, `sensors` (its wired sensors' tools in port order, default
//! `receiver,witness`: a second sensor is the witness receiver).
//! Flock of Birds keys: `baud` (the unit's DIP-switch rate, default
//! 115200), `mode` (`stream`, the default, or `point`) and `reset` (`rts`,
//! the default, or `none`). OpenIGTLink keys: `map` (`StylusToTracker=stylus,...`) and `clock`
//! (`host`, the default, or `device`).

use crate::core::sample::{Device, Tool};
use crate::devices::fob::{FobOptions, FobTracker};
use crate::devices::igtl::{IgtlClock, IgtlOptions, IgtlTracker};
use crate::devices::ndi::codec::Baud;
use crate::devices::ndi::{NdiConfig, NdiTracker, ReplyMode};
use crate::devices::{DeviceError, Tracker};

/// A parsed device spec.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceSpec {
    /// NDI Combined API (Polaris, Vega, Aurora) on a serial port.
    Ndi {
        path: String,
        baud: Baud,
        mode: ReplyMode,
        /// `sensors=`: the magnetic tools of the wired sensors in port
        /// order (default: receiver, then a witness if plugged in).
        sensors: Option<Vec<Tool>>,
    },
    /// Ascension Flock of Birds / miniBIRD on a serial port.
    /// Flock of Birds / miniBIRD on a serial port; the query options are
    /// those of [`FobOptions::set`] (baud, range, hemisphere, mode, rotation, reset).
    Fob { path: String, options: FobOptions },
    /// OpenIGTLink server (e.g. PLUS) at host:port; `map` is an optional
    /// `Name=tool,...` transform map, `device_clock` stamps samples with the
    /// sender's time stamps.
    Igtl {
        host: String,
        port: u16,
        map: Option<String>,
        device_clock: bool,
    },
}

/// Port of `igtl:HOST` when none is given (the OpenIGTLink default).
pub const IGTL_DEFAULT_PORT: u16 = 18944;

/// Why a spec string is not understood.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("device spec {spec:?}: {message} (expected ndi:PORT, fob:PORT or igtl:HOST[:PORT])")]
pub struct SpecError {
    pub spec: String,
    pub message: String,
}

/// Parse `ndi:/dev/ttyUSB1?baud=115200&reply=tx`, `fob:/dev/ttyUSB0`, `igtl:localhost:18944`.
pub fn parse_spec(spec: &str) -> Result<DeviceSpec, SpecError> {
    let fail = |m: &str| SpecError {
        spec: spec.to_string(),
        message: m.to_string(),
    };
    let (kind, rest) = spec.split_once(':').ok_or_else(|| fail("no device kind"))?;
    let (address, query) = match rest.split_once('?') {
        Some((a, q)) => (a, q),
        None => (rest, ""),
    };
    if address.is_empty() {
        return Err(fail("no port or address"));
    }
    let mut params = Vec::new();
    for kv in query.split('&').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| fail(&format!("option {kv:?} is not key=value")))?;
        params.push((k, v));
    }
    match kind.to_ascii_lowercase().as_str() {
        "ndi" => {
            let mut baud = Baud::B115200;
            let mut mode = ReplyMode::Binary;
            let mut sensors = None;
            for (k, v) in params {
                match k {
                    "sensors" => sensors = Some(parse_sensors(v).map_err(|m| fail(&m))?),
                    "baud" => {
                        baud = v
                            .parse::<u32>()
                            .ok()
                            .and_then(Baud::from_rate)
                            .ok_or_else(|| fail(&format!("baud {v:?} is not one COMM can set")))?;
                    }
                    "reply" => {
                        mode = match v.to_ascii_lowercase().as_str() {
                            "bx" => ReplyMode::Binary,
                            "tx" => ReplyMode::Text,
                            _ => return Err(fail(&format!("reply {v:?} must be bx or tx"))),
                        }
                    }
                    _ => return Err(fail(&format!("unknown NDI option {k:?}"))),
                }
            }
            Ok(DeviceSpec::Ndi {
                path: address.to_string(),
                baud,
                mode,
                sensors,
            })
        }
        "fob" => {
            let mut options = FobOptions::default();
            for (k, v) in params {
                options.set(k, v).map_err(|m| fail(&m))?;
            }
            options.validate().map_err(|m| fail(&m))?;
            Ok(DeviceSpec::Fob {
                path: address.to_string(),
                options,
            })
        }
        "igtl" => {
            // HOST alone (or [v6] alone) means the OpenIGTLink default port.
            let (host, port) = match address.rsplit_once(':') {
                Some((h, p)) if !address.ends_with(']') => (
                    h,
                    p.parse::<u16>()
                        .map_err(|_| fail(&format!("port {p:?} is not a number")))?,
                ),
                _ => (address, IGTL_DEFAULT_PORT),
            };
            if host.is_empty() {
                return Err(fail("OpenIGTLink needs HOST[:PORT]"));
            }
            let mut map = None;
            let mut device_clock = false;
            for (k, v) in params {
                match k {
                    "map" => {
                        crate::devices::igtl::client::parse_tool_map(v)
                            .map_err(|e| fail(&format!("map: {e}")))?;
                        map = Some(v.to_string());
                    }
                    "clock" => {
                        device_clock = match v {
                            "host" => false,
                            "device" => true,
                            _ => return Err(fail(&format!("clock {v:?} must be host or device"))),
                        }
                    }
                    _ => return Err(fail(&format!("unknown OpenIGTLink option {k:?}"))),
                }
            }
            Ok(DeviceSpec::Igtl {
                host: host.to_string(),
                port,
                map,
                device_clock,
            })
        }
        other => Err(fail(&format!("unknown device kind {other:?}"))),
    }
}

/// Open the tracker for `spec` in the role `device`. `roms` are the passive
/// tool definitions (tool, file bytes) for an optical NDI tracker, in the
/// order they are loaded; an optical NDI tracker without them tracks wired
/// (active) tools as stylus then generator; a magnetic NDI tracker (Aurora)
/// tracks its sensors as [`ndi_config`] says.
pub fn open_tracker(
    spec: &DeviceSpec,
    device: Device,
    roms: &[(Tool, Vec<u8>)],
) -> Result<Box<dyn Tracker>, DeviceError> {
    match spec {
        DeviceSpec::Ndi { .. } => Ok(Box::new(NdiTracker::open(ndi_config(spec, device, roms)?)?)),
        DeviceSpec::Fob { path, options } => {
            if device != Device::Magnetic {
                return Err(DeviceError::Protocol(
                    "a Flock of Birds is a magnetic tracker; give it as --magnetic".into(),
                ));
            }
            Ok(Box::new(FobTracker::open(path, options)?))
        }
        DeviceSpec::Igtl {
            host,
            port,
            map,
            device_clock,
        } => {
            let mut options = IgtlOptions::default();
            if let Some(m) = map {
                options = options.with_map(m).map_err(DeviceError::Protocol)?;
            }
            if *device_clock {
                options.clock = IgtlClock::Device;
            }
            // Only the tools this role observes.
            options.tools.retain(|(_, t)| t.device() == device);
            if options.tools.is_empty() {
                return Err(DeviceError::Protocol(format!(
                    "the OpenIGTLink map names no {} tool",
                    device.as_str()
                )));
            }
            Ok(Box::new(IgtlTracker::connect(
                &format!("{host}:{port}"),
                &options,
            )?))
        }
    }
}

/// The driver configuration of an NDI spec in the role `device` (see
/// [`open_tracker`]). An Aurora's wired sensors are, in port-handle order,
/// the `sensors=` tools, by default the receiver and then, if a second
/// sensor is plugged in, the witness receiver (no warning when there is
/// none).
pub fn ndi_config(
    spec: &DeviceSpec,
    device: Device,
    roms: &[(Tool, Vec<u8>)],
) -> Result<NdiConfig, DeviceError> {
    let DeviceSpec::Ndi {
        path,
        baud,
        mode,
        sensors,
    } = spec
    else {
        return Err(DeviceError::Protocol("not an NDI device spec".into()));
    };
    let mut config = NdiConfig::new(path.clone(), device);
    config.baud = *baud;
    config.mode = *mode;
    match device {
        Device::Optical if roms.is_empty() => config.wired_tools = vec![Tool::Stylus, Tool::Generator],
        Device::Optical => config.passive_tools = roms.to_vec(),
        Device::Magnetic => {
            if !roms.is_empty() {
                return Err(DeviceError::Protocol(
                    ".rom files are for the optical tracker, not for the magnetic one".into(),
                ));
            }
            match sensors {
                Some(tools) => config.wired_tools = tools.clone(),
                None => {
                    config.wired_tools = vec![Tool::Receiver, Tool::Witness];
                    config.optional_tools = vec![Tool::Witness];
                }
            }
        }
    }
    Ok(config)
}

/// The `sensors=` option of an NDI magnetic tracker: the magnetic tools
/// its wired sensors are, in port-handle order (`receiver,witness` or
/// `witness,receiver`; `receiver` alone ignores a second sensor).
fn parse_sensors(v: &str) -> Result<Vec<Tool>, String> {
    let mut tools = Vec::new();
    for name in v.split(',').map(str::trim) {
        let tool = Tool::parse(name)
            .filter(|t| t.device() == Device::Magnetic)
            .ok_or_else(|| format!("sensors: {name:?} is not a magnetic tool (receiver, witness)"))?;
        if tools.contains(&tool) {
            return Err(format!("sensors: {name} is named twice"));
        }
        tools.push(tool);
    }
    if !tools.contains(&Tool::Receiver) {
        return Err("sensors: one of them must be the receiver".into());
    }
    Ok(tools)
}

/// `[stylus=|generator=]FILE` tool-definition arguments resolved to
/// (tool, file bytes) in loading order; a bare file name takes the next of
/// stylus, generator.
pub fn load_roms(args: &[String]) -> Result<Vec<(Tool, Vec<u8>)>, String> {
    let mut out: Vec<(Tool, Vec<u8>)> = Vec::new();
    let mut default_order = [Tool::Stylus, Tool::Generator].into_iter();
    for a in args.iter().map(|a| a.trim()).filter(|a| !a.is_empty()) {
        let (tool, path) = match a.split_once('=') {
            Some(("stylus", p)) => (Tool::Stylus, p),
            Some(("generator", p)) => (Tool::Generator, p),
            _ => match default_order.next() {
                Some(t) => (t, a),
                None => {
                    return Err(format!(
                        "{a}: only two tools (stylus, generator) are tracked optically"
                    ));
                }
            },
        };
        if out.iter().any(|(t, _)| *t == tool) {
            return Err(format!(
                "{a}: the {} already has a tool definition",
                tool.as_str()
            ));
        }
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read tool definition {path}: {e}"))?;
        out.push((tool, bytes));
    }
    Ok(out)
}

/// A tracker that opens its device on the stream thread, at its first
/// `read`, so whoever starts it (the GUI) never waits for a serial
/// initialisation or a TCP connect. A failure to open ends the stream with
/// the reason, like any device failure.
pub struct DeferredTracker {
    spec_text: String,
    spec: DeviceSpec,
    device: Device,
    roms: Vec<(Tool, Vec<u8>)>,
    inner: Option<Box<dyn Tracker>>,
}

impl DeferredTracker {
    /// Check the spec now (a typo is reported at once); open later.
    pub fn new(spec: &str, device: Device, roms: Vec<(Tool, Vec<u8>)>) -> Result<Self, SpecError> {
        Ok(Self {
            spec_text: spec.to_string(),
            spec: parse_spec(spec)?,
            device,
            roms,
            inner: None,
        })
    }
}

impl Tracker for DeferredTracker {
    fn describe(&self) -> String {
        match &self.inner {
            Some(t) => t.describe(),
            None => format!("{} ({})", self.spec_text, self.device.as_str()),
        }
    }

    fn read(&mut self) -> Result<Vec<crate::core::sample::Sample>, DeviceError> {
        if self.inner.is_none() {
            self.inner = Some(open_tracker(&self.spec, self.device, &self.roms)?);
        }
        match self.inner.as_mut() {
            Some(t) => t.read(),
            None => Ok(vec![]),
        }
    }

    fn take_warnings(&mut self) -> Vec<String> {
        self.inner.as_mut().map(|t| t.take_warnings()).unwrap_or_default()
    }

    fn status(&self) -> crate::devices::DeviceStatus {
        match &self.inner {
            Some(t) => t.status(),
            None => crate::devices::DeviceStatus {
                message: "opening".into(),
                ..Default::default()
            },
        }
    }

    fn shutdown(&mut self) {
        if let Some(t) = self.inner.as_mut() {
            t.shutdown();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::devices::fob::FobMode;

    #[test]
    fn specs_parse_and_bad_ones_say_why() {
        assert_eq!(
            parse_spec("ndi:/dev/ttyUSB1").unwrap(),
            DeviceSpec::Ndi {
                path: "/dev/ttyUSB1".into(),
                baud: Baud::B115200,
                mode: ReplyMode::Binary,
                sensors: None
            }
        );
        assert_eq!(
            parse_spec("ndi:/dev/ttyS0?baud=57600&reply=tx").unwrap(),
            DeviceSpec::Ndi {
                path: "/dev/ttyS0".into(),
                baud: Baud::B57600,
                mode: ReplyMode::Text,
                sensors: None
            }
        );
        // an Aurora with the witness on the first port
        assert_eq!(
            parse_spec("ndi:/dev/ttyUSB2?sensors=witness,receiver").unwrap(),
            DeviceSpec::Ndi {
                path: "/dev/ttyUSB2".into(),
                baud: Baud::B115200,
                mode: ReplyMode::Binary,
                sensors: Some(vec![Tool::Witness, Tool::Receiver])
            }
        );
        for bad in [
            "stylus,receiver",
            "receiver,receiver",
            "witness",
            "receiver,banana",
        ] {
            let e = parse_spec(&format!("ndi:/dev/ttyUSB2?sensors={bad}")).unwrap_err();
            assert!(e.to_string().contains("sensors"), "{bad}: {e}");
        }
        assert_eq!(
            parse_spec("fob:/dev/ttyUSB0").unwrap(),
            DeviceSpec::Fob {
                path: "/dev/ttyUSB0".into(),
                options: FobOptions::default()
            }
        );
        assert_eq!(
            parse_spec("fob:/dev/ttyS1?baud=38400&mode=point&reset=none").unwrap(),
            DeviceSpec::Fob {
                path: "/dev/ttyS1".into(),
                options: FobOptions {
                    baud_rate: 38_400,
                    mode: FobMode::Point,
                    rts_reset: false,
                    ..FobOptions::default()
                }
            }
        );
        assert!(parse_spec("fob:/dev/ttyS1?mode=fast").is_err());
        // a witness bird on the FBB: group mode, stream only, its own address
        assert_eq!(
            parse_spec("fob:/dev/ttyS1?witness=2").unwrap(),
            DeviceSpec::Fob {
                path: "/dev/ttyS1".into(),
                options: FobOptions {
                    witness_address: Some(2),
                    ..FobOptions::default()
                }
            }
        );
        for (bad, says) in [
            ("witness=1", "both FBB address 1"),
            ("witness=3&receiver=3", "both FBB address 3"),
            ("witness=2&mode=point", "mode=stream"),
            ("witness=15", "1 .. 14"),
            ("witness=x", "1 .. 14"),
        ] {
            let e = parse_spec(&format!("fob:/dev/ttyS1?{bad}"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert_eq!(
            parse_spec("igtl:localhost:18944").unwrap(),
            DeviceSpec::Igtl {
                host: "localhost".into(),
                port: 18944,
                map: None,
                device_clock: false
            }
        );
        assert_eq!(
            parse_spec("igtl:127.0.0.1:18944?map=ProbeToTracker=stylus&clock=device").unwrap(),
            DeviceSpec::Igtl {
                host: "127.0.0.1".into(),
                port: 18944,
                map: Some("ProbeToTracker=stylus".into()),
                device_clock: true
            }
        );
        assert!(parse_spec("igtl:h:1?map=Probe=banana").is_err());
        let e = parse_spec("ndi:/dev/x?baud=12345").unwrap_err().to_string();
        assert!(e.contains("baud \"12345\""), "{e}");
        assert!(
            parse_spec("usb:/dev/x")
                .unwrap_err()
                .to_string()
                .contains("unknown device kind")
        );
        assert!(parse_spec("/dev/ttyUSB0").is_err());
        // no port: the OpenIGTLink default, as the README says
        assert_eq!(
            parse_spec("igtl:trackerpc?clock=device").unwrap(),
            DeviceSpec::Igtl {
                host: "trackerpc".into(),
                port: 18944,
                map: None,
                device_clock: true
            }
        );
        assert!(matches!(
            parse_spec("igtl:[::1]").unwrap(),
            DeviceSpec::Igtl { ref host, port: 18944, .. } if host == "[::1]"
        ));
        assert!(parse_spec("igtl:").is_err());
        assert!(parse_spec("igtl::18944").is_err());
        assert!(parse_spec("ndi:").is_err());
    }
}
