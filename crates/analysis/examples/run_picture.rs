//! Draws the `run --plot` picture from a recording's own topics (the flows, the line
//! pressures, the steps and Q_av per cycle), without running again: to look at the picture
//! of a long run.
//!
//!     cargo run -p pumpbench-analysis --example run_picture -- RUN.mcap OUT.png

use pumpbench_analysis::run_figure::{draw_run, RunPicture};
use pumpbench_host_core::{
    events::RunEvent,
    topics::{CycleQav, LinePressures, ModelQ, QMeasured, UnitStep},
};
use pumpbench_record::{salvage::ReadLimits, stream::RunStream};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, input, output] = args.as_slice() else {
        return Err("usage: run_picture RUN.mcap OUT.png".into());
    };
    let paths = [std::path::PathBuf::from(input)];
    let mut stream = RunStream::open(&paths, &ReadLimits::default())?;
    let cfg: pumpbench_host_core::core::CoreConfig = stream
        .metadata()
        .get(pumpbench_record::METADATA_RUN_CONFIG)
        .and_then(|rc| rc.get("core_config"))
        .and_then(|c| serde_json::from_str(c).ok())
        .ok_or("no core_config in the recording")?;
    let period = cfg.drive.sequence.len() as f64 / cfg.drive.freq_hz;
    let mut picture = RunPicture::new(period);
    while let Some(m) = stream.next_message()? {
        let ev = match m.topic.as_str() {
            "/signal/q_measured" => {
                serde_json::from_slice::<QMeasured>(&m.data).map(RunEvent::QMeasured)
            }
            "/model/q" => serde_json::from_slice::<ModelQ>(&m.data).map(RunEvent::ModelQ),
            "/lines/pressure" => {
                serde_json::from_slice::<LinePressures>(&m.data).map(RunEvent::Lines)
            }
            "/unit/step" => serde_json::from_slice::<UnitStep>(&m.data).map(RunEvent::Step),
            "/cycle/qav" => serde_json::from_slice::<CycleQav>(&m.data).map(RunEvent::CycleQav),
            _ => continue,
        };
        if let Ok(ev) = ev {
            picture.on_event(&ev);
        }
    }
    let name = std::path::Path::new(input)
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let title = format!(
        "{name}: pump {}, p0 = {} kPa, f = {} Hz",
        cfg.pump.name,
        cfg.drive.p0_pa * 1e-3,
        cfg.drive.freq_hz
    );
    draw_run(std::path::Path::new(output), &title, &picture, true)?;
    Ok(())
}
