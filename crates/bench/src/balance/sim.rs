//! A simulated OHAUS balance: the mass of the outlet reservoir grows by ρ_water · ΔV for
//! the volume increments the caller feeds (∫Q_out dt from the model or the simulated
//! unit), plus seeded Gaussian noise, rounded to the display resolution (EX224: 0.1 mg,
//! i.e. grams with 4 decimals). It speaks `IP` / `P` (print once), `CP` (continuous
//! print every `print_interval_s`), `0P` (stop), `Z` / `T` (zero / tare) and answers
//! anything else with `ES`, like the real one.
//!
//! [`SimulatedBalance`] is sans-IO (`on_bytes`, `advance`); [`serve_simulated_balance`]
//! drives it over any byte stream (a pseudo-terminal master, `tokio::io::duplex`).

use super::WATER_DENSITY_20C_KG_M3;
use crate::balance::{
    error::BalanceError,
    ohaus::{format_reading, MassUnit, OhausReading},
};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

/// Longest command line the simulated balance buffers, bytes.
const MAX_COMMAND_LEN: usize = 32;

/// Settings of the simulated balance.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimBalanceSettings {
    /// Density of the water fed in, kg/m³.
    pub water_density_kg_m3: f64,
    /// Mass on the pan at the start (before any tare), kg.
    pub initial_mass_kg: f64,
    /// Standard deviation of the Gaussian reading noise, kg.
    pub noise_sd_kg: f64,
    /// Unit printed.
    pub display_unit: MassUnit,
    /// Decimals printed (the resolution is 10^−decimals of the unit).
    pub display_decimals: u8,
    /// Interval of continuous printing, s.
    pub print_interval_s: f64,
    /// A reading differing from the previous printed one by more than this is marked
    /// unstable (`?`), kg.
    pub stability_band_kg: f64,
    /// Seed of the noise generator.
    pub seed: u64,
}

impl Default for SimBalanceSettings {
    /// An EX224: grams with 4 decimals (0.1 mg), 0.1 mg noise, 10 prints per second.
    fn default() -> Self {
        SimBalanceSettings {
            water_density_kg_m3: WATER_DENSITY_20C_KG_M3,
            initial_mass_kg: 0.0,
            noise_sd_kg: 1e-7,
            display_unit: MassUnit::Gram,
            display_decimals: 4,
            print_interval_s: 0.1,
            stability_band_kg: 1e-6,
            seed: 0x5EED_0BA1,
        }
    }
}

/// The simulated balance (sans-IO).
#[derive(Debug, Clone)]
pub struct SimulatedBalance {
    settings: SimBalanceSettings,
    mass_kg: f64,
    tare_kg: f64,
    rng: Pcg64,
    noise: Normal<f64>,
    continuous: bool,
    since_print_s: f64,
    last_printed_kg: Option<f64>,
    command: Vec<u8>,
    lines_printed: u64,
}

impl SimulatedBalance {
    /// A balance; validates the settings.
    pub fn new(settings: SimBalanceSettings) -> Result<Self, BalanceError> {
        let bad = |name, value, allowed| BalanceError::InvalidSetting {
            name,
            value,
            allowed,
        };
        let s = &settings;
        if !(s.water_density_kg_m3.is_finite() && s.water_density_kg_m3 > 0.0) {
            return Err(bad(
                "water_density_kg_m3",
                s.water_density_kg_m3,
                "finite, > 0",
            ));
        }
        if !s.initial_mass_kg.is_finite() {
            return Err(bad("initial_mass_kg", s.initial_mass_kg, "finite"));
        }
        if !(s.noise_sd_kg.is_finite() && s.noise_sd_kg >= 0.0) {
            return Err(bad("noise_sd_kg", s.noise_sd_kg, "finite, >= 0"));
        }
        if s.display_decimals > 8 {
            return Err(bad(
                "display_decimals",
                f64::from(s.display_decimals),
                "0..=8",
            ));
        }
        if !(s.print_interval_s.is_finite() && s.print_interval_s >= 1e-3) {
            return Err(bad(
                "print_interval_s",
                s.print_interval_s,
                "finite, >= 0.001",
            ));
        }
        if s.stability_band_kg.is_nan() || s.stability_band_kg < 0.0 {
            return Err(bad("stability_band_kg", s.stability_band_kg, ">= 0"));
        }
        let noise = Normal::new(0.0, s.noise_sd_kg)
            .map_err(|_| bad("noise_sd_kg", s.noise_sd_kg, "finite, >= 0"))?;
        Ok(SimulatedBalance {
            settings,
            mass_kg: settings.initial_mass_kg,
            tare_kg: 0.0,
            rng: Pcg64::seed_from_u64(settings.seed),
            noise,
            continuous: false,
            since_print_s: 0.0,
            last_printed_kg: None,
            command: Vec::with_capacity(MAX_COMMAND_LEN),
            lines_printed: 0,
        })
    }

    /// The settings.
    pub fn settings(&self) -> &SimBalanceSettings {
        &self.settings
    }

    /// Adds a volume of water that reached the reservoir, m³ (mass += ρ · ΔV).
    pub fn add_volume_m3(&mut self, volume_m3: f64) {
        if volume_m3.is_finite() {
            self.mass_kg += volume_m3 * self.settings.water_density_kg_m3;
        }
    }

    /// True mass on the pan (no noise, no tare), kg.
    pub fn mass_kg(&self) -> f64 {
        self.mass_kg
    }

    /// Whether continuous printing (`CP`) is on.
    pub fn is_continuous(&self) -> bool {
        self.continuous
    }

    /// Lines printed so far (readings and `ES`).
    pub fn lines_printed(&self) -> u64 {
        self.lines_printed
    }

    /// A reading of the displayed (tared, noisy, rounded) mass.
    pub fn reading(&mut self) -> OhausReading {
        let noisy_kg = self.mass_kg - self.tare_kg + self.noise.sample(&mut self.rng);
        let unit = self.settings.display_unit;
        let decimals = self.settings.display_decimals;
        let steps = noisy_kg / unit.kg_per_unit() * 10f64.powi(i32::from(decimals));
        // Clamp to what a 15-digit display holds.
        let mantissa = steps.round().clamp(-9.99e14, 9.99e14) as i64;
        let reading = OhausReading {
            mantissa,
            decimals,
            unit,
            stable: true,
            mode: None,
        };
        let shown_kg = reading.mass_kg();
        let stable = self
            .last_printed_kg
            .is_none_or(|last| (shown_kg - last).abs() <= self.settings.stability_band_kg);
        self.last_printed_kg = Some(shown_kg);
        OhausReading { stable, ..reading }
    }

    fn print(&mut self, out: &mut Vec<u8>) {
        let r = self.reading();
        out.extend_from_slice(format_reading(&r).as_bytes());
        self.lines_printed += 1;
    }

    fn error_reply(&mut self, out: &mut Vec<u8>) {
        out.extend_from_slice(b"ES\r\n");
        self.lines_printed += 1;
    }

    /// Bytes from the host; replies are appended to `out`. Commands end at CR or LF.
    pub fn on_bytes(&mut self, bytes: &[u8], out: &mut Vec<u8>) {
        for &b in bytes {
            if b == b'\r' || b == b'\n' {
                let command = std::mem::take(&mut self.command);
                self.execute(command.trim_ascii(), out);
                self.command = command;
                self.command.clear();
            } else if self.command.len() < MAX_COMMAND_LEN {
                self.command.push(b);
            } else {
                // Overlong: make sure it is refused when its line ends.
                self.command.clear();
                self.command.extend_from_slice(b"\x00overlong");
            }
        }
    }

    fn execute(&mut self, command: &[u8], out: &mut Vec<u8>) {
        let upper = |c: &[u8]| -> [u8; 4] {
            let mut u = [0u8; 4];
            for (d, s) in u.iter_mut().zip(c) {
                *d = s.to_ascii_uppercase();
            }
            u
        };
        if command.is_empty() {
            return;
        }
        if command.len() > 4 {
            return self.error_reply(out);
        }
        match &upper(command)[..command.len()] {
            b"IP" | b"P" => self.print(out),
            b"CP" => {
                self.continuous = true;
                self.since_print_s = 0.0;
            }
            b"0P" => self.continuous = false,
            b"Z" | b"T" => {
                self.tare_kg = self.mass_kg;
                self.last_printed_kg = None;
            }
            _ => self.error_reply(out),
        }
    }

    /// Advances time by `dt_s`; in continuous mode prints every `print_interval_s`.
    pub fn advance(&mut self, dt_s: f64, out: &mut Vec<u8>) {
        if !self.continuous || dt_s.is_nan() || dt_s <= 0.0 {
            return;
        }
        self.since_print_s += dt_s;
        let interval = self.settings.print_interval_s;
        // Tolerate float noise so that advance(interval) prints every time.
        while self.since_print_s >= interval * (1.0 - 1e-9) {
            self.since_print_s = (self.since_print_s - interval).max(0.0);
            self.print(out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::balance::ohaus::{parse_line, OhausLine};

    fn quiet() -> SimBalanceSettings {
        SimBalanceSettings {
            noise_sd_kg: 0.0,
            ..Default::default()
        }
    }

    #[test]
    fn prints_on_ip_and_refuses_unknown() {
        let mut b = SimulatedBalance::new(quiet()).unwrap();
        b.add_volume_m3(1e-6); // 1 mL → 0.9982 g
        let mut out = Vec::new();
        b.on_bytes(b"IP\r\n", &mut out);
        assert_eq!(out, b"     0.9982 g\r\n");
        out.clear();
        b.on_bytes(b"XYZ\r\n", &mut out);
        assert_eq!(out, b"ES\r\n");
        assert_eq!(b.lines_printed(), 2);
    }

    #[test]
    fn continuous_print_follows_the_interval() {
        let mut b = SimulatedBalance::new(quiet()).unwrap();
        let mut out = Vec::new();
        b.advance(1.0, &mut out);
        assert!(out.is_empty());
        b.on_bytes(b"CP\r\n", &mut out);
        for _ in 0..10 {
            b.advance(0.1, &mut out);
        }
        assert_eq!(
            out.split(|&c| c == b'\n').filter(|l| !l.is_empty()).count(),
            10
        );
        b.on_bytes(b"0P\n", &mut out);
        out.clear();
        b.advance(1.0, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn tare_and_resolution() {
        let mut b = SimulatedBalance::new(quiet()).unwrap();
        b.add_volume_m3(1e-5);
        b.on_bytes(b"T\r", &mut Vec::new());
        b.add_volume_m3(0.04e-9 / 0.9982); // 0.04 mg rounds away
        let r = b.reading();
        assert_eq!(r.mantissa, 0);
        b.add_volume_m3(0.07e-9 / 0.9982); // 0.11 mg in total
        let r = b.reading();
        assert_eq!((r.mantissa, r.decimals), (1, 4));
        let mut out = Vec::new();
        b.on_bytes(b"IP\n", &mut out);
        assert!(matches!(parse_line(&out), Ok(OhausLine::Reading(_))));
    }
}
