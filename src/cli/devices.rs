//! `emcal devices`: list the serial ports trackers can be opened on.

use anyhow::Context;

#[derive(Debug, clap::Args)]
pub struct DevicesArgs {}

pub fn run(_args: DevicesArgs) -> anyhow::Result<()> {
    let ports = serialport::available_ports().context("cannot list serial ports")?;
    print!("{}", listing(&ports));
    Ok(())
}

/// The text `emcal devices` prints for these ports.
pub fn listing(ports: &[serialport::SerialPortInfo]) -> String {
    if ports.is_empty() {
        return "No serial ports found. USB-serial adapters appear as /dev/ttyUSB* or /dev/ttyACM* \
                once plugged in; you also need permission to open them (e.g. the dialout group).\n"
            .to_string();
    }
    let mut s = String::new();
    for p in ports {
        s.push_str(&format!("{}\t{}\n", p.port_name, describe(&p.port_type)));
    }
    s.push_str("Use one with `emcal record`, e.g. --optical ndi:PORT or --magnetic fob:PORT.\n");
    s
}

fn describe(t: &serialport::SerialPortType) -> String {
    match t {
        serialport::SerialPortType::UsbPort(u) => {
            let mut d = format!("USB {:04x}:{:04x}", u.vid, u.pid);
            for x in [&u.manufacturer, &u.product, &u.serial_number]
                .into_iter()
                .flatten()
            {
                d.push(' ');
                d.push_str(x);
            }
            d
        }
        serialport::SerialPortType::PciPort => "PCI serial port".into(),
        serialport::SerialPortType::BluetoothPort => "Bluetooth serial port".into(),
        serialport::SerialPortType::Unknown => "serial port".into(),
    }
}
