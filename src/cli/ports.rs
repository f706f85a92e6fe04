//! `pumpbench ports`: the serial ports this machine reports, to pick one for
//! `--serial PORT[@BAUD]` or `--can slcan:PORT[@BAUD]`.
//!
//! Results go to stdout (a readable list, or with `--json` one JSON array);
//! when no port is found a readable note says so (on stderr with `--json`,
//! so stdout stays valid JSON: `[]`). Pseudo-terminals are never listed.

use anyhow::Context;

use pumpbench_runtime::link::serial::{list_ports, PortInfo};

/// Arguments of `pumpbench ports`.
#[derive(Debug, clap::Args)]
pub struct PortsArgs {
    /// Print one JSON array of ports instead of the readable list.
    #[arg(long)]
    pub json: bool,
}

const NONE_FOUND: &str = "no serial ports found. Plug in the USB-serial or USB-CAN (slcan) adapter \
and check its driver (dmesg) and permissions (group dialout); containers and VMs usually have none. \
Without hardware, `--sim` runs against the simulated unit.";

/// Runs `pumpbench ports`.
pub fn run(a: PortsArgs) -> anyhow::Result<()> {
    let ports = list_ports().context("listing serial ports")?;
    if a.json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&ports).context("encoding the port list")?
        );
        if ports.is_empty() {
            eprintln!("{NONE_FOUND}");
        }
        return Ok(());
    }
    if ports.is_empty() {
        outln!("{NONE_FOUND}");
        return Ok(());
    }
    for p in &ports {
        outln!("{}", describe(p));
    }
    Ok(())
}

/// One readable line per port.
fn describe(p: &PortInfo) -> String {
    let mut line = format!("{:<24} {}", p.path, p.kind);
    if let (Some(vid), Some(pid)) = (p.usb_vid, p.usb_pid) {
        line.push_str(&format!(" {vid:04x}:{pid:04x}"));
    }
    for s in [&p.manufacturer, &p.product].into_iter().flatten() {
        line.push(' ');
        line.push_str(s);
    }
    if let Some(sn) = &p.serial_number {
        line.push_str(&format!(" (serial {sn})"));
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn describes_usb_and_plain_ports() {
        let usb = PortInfo {
            path: "/dev/ttyUSB0".into(),
            kind: "usb",
            usb_vid: Some(0x0403),
            usb_pid: Some(0x6001),
            manufacturer: Some("FTDI".into()),
            product: Some("FT232R".into()),
            serial_number: Some("A1".into()),
        };
        let d = describe(&usb);
        assert!(d.starts_with("/dev/ttyUSB0"), "{d}");
        assert!(d.contains("usb 0403:6001 FTDI FT232R (serial A1)"), "{d}");
        let plain = PortInfo {
            path: "/dev/ttyS0".into(),
            kind: "unknown",
            usb_vid: None,
            usb_pid: None,
            manufacturer: None,
            product: None,
            serial_number: None,
        };
        assert_eq!(
            describe(&plain).split_whitespace().collect::<Vec<_>>(),
            ["/dev/ttyS0", "unknown"]
        );
        let json = serde_json::to_string(&plain).unwrap();
        assert_eq!(json, r#"{"path":"/dev/ttyS0","kind":"unknown"}"#);
    }
}
