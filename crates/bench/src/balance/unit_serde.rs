//! serde for [`MassUnit`] as its printed symbol (`"g"`, `"mg"`, `"kg"`, …), kept out of
//! `ohaus.rs` so that file stays `std`-only for the fuzz crate.

use crate::balance::ohaus::MassUnit;
use serde::{de, Deserialize, Deserializer, Serialize, Serializer};

impl Serialize for MassUnit {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.symbol())
    }
}

impl<'de> Deserialize<'de> for MassUnit {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let symbol = String::deserialize(deserializer)?;
        MassUnit::from_symbol(symbol.as_bytes()).ok_or_else(|| {
            de::Error::invalid_value(
                de::Unexpected::Str(&symbol),
                &"a mass unit: mg, g, kg, ct, oz, ozt, lb, dwt, GN",
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn symbol_round_trip() {
        for u in MassUnit::ALL {
            let json = serde_json::to_string(&u).unwrap();
            assert_eq!(serde_json::from_str::<MassUnit>(&json).unwrap(), u);
        }
        assert!(serde_json::from_str::<MassUnit>("\"lbs\"").is_err());
    }
}
