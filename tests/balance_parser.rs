//! OHAUS line parsing: never panics, format → parse round trips, terminator and blank
//! variants, and the reader's counters under any chunking.

use proptest::prelude::*;
use pumpbench_bench::balance::{
    format_reading, parse_line, BalanceReader, MassUnit, OhausLine, OhausReading, WeighMode,
};

fn unit() -> impl Strategy<Value = MassUnit> {
    proptest::sample::select(MassUnit::ALL.to_vec())
}

fn mode() -> impl Strategy<Value = Option<WeighMode>> {
    proptest::option::of(proptest::sample::select(vec![
        WeighMode::Gross,
        WeighMode::Net,
        WeighMode::Total,
    ]))
}

fn reading() -> impl Strategy<Value = OhausReading> {
    (
        -999_999_999_999_999i64..=999_999_999_999_999,
        0u8..=15,
        unit(),
        any::<bool>(),
        mode(),
    )
        .prop_map(|(mantissa, decimals, unit, stable, mode)| OhausReading {
            mantissa,
            decimals,
            unit,
            stable,
            mode,
        })
}

fn terminator() -> impl Strategy<Value = &'static str> {
    proptest::sample::select(vec!["\r\n", "\n", "\r", "\n\r", "\r\n\r\n"])
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let _ = parse_line(&bytes);
        let mut reader = BalanceReader::new();
        let n = reader.feed(&bytes).count() as u64;
        let c = reader.counters();
        prop_assert_eq!(c.lines, c.readings + c.error_replies + c.malformed);
        prop_assert_eq!(n, c.readings + c.error_replies);
    }

    #[test]
    fn random_strings_never_panic(s in "\\PC{0,80}", t in "[ 0-9.+\\-?gmkGNETSOLAoz:\\t\\r\\n]{0,60}") {
        let _ = parse_line(s.as_bytes());
        let _ = parse_line(t.as_bytes());
        let mut reader = BalanceReader::new();
        let _ = reader.feed(s.as_bytes()).count();
        let _ = reader.feed(t.as_bytes()).count();
    }

    #[test]
    fn format_parse_round_trip(r in reading()) {
        let line = format_reading(&r);
        prop_assert_eq!(parse_line(line.as_bytes()), Ok(OhausLine::Reading(r)));
        // SI inside: the mass is the printed value times the unit.
        let printed: f64 = line.split_whitespace().next().unwrap().parse().unwrap();
        prop_assert_eq!(r.value_in_unit(), printed);
        prop_assert_eq!(r.mass_kg(), printed * r.unit.kg_per_unit());
    }

    /// Readings with any terminator, extra blanks, split anywhere, interleaved with
    /// garbage and ES replies: the reader yields exactly the readings and counts the rest.
    #[test]
    fn reader_finds_every_reading(
        items in proptest::collection::vec((reading(), terminator(), 0usize..4, 0usize..4, 0u8..10), 1..20),
        chunk in 1usize..40,
    ) {
        let mut stream = Vec::new();
        let mut expected = Vec::new();
        let (mut garbage, mut es) = (0u64, 0u64);
        for (r, term, lead, trail, kind) in &items {
            match kind {
                0 => {
                    stream.extend_from_slice(b"garbage line 1.2.3\r\n");
                    garbage += 1;
                }
                1 => {
                    stream.extend_from_slice(b"ES\r\n");
                    expected.push(OhausLine::ErrorReply);
                    es += 1;
                }
                _ => {}
            }
            let body = format_reading(r);
            let body = body.trim_end_matches("\r\n");
            stream.extend(std::iter::repeat_n(b' ', *lead));
            stream.extend_from_slice(body.as_bytes());
            stream.extend(std::iter::repeat_n(b' ', *trail));
            stream.extend_from_slice(term.as_bytes());
            expected.push(OhausLine::Reading(*r));
        }
        let mut reader = BalanceReader::new();
        let mut got = Vec::new();
        for piece in stream.chunks(chunk) {
            got.extend(reader.feed(piece));
        }
        prop_assert_eq!(&got, &expected);
        let c = reader.counters();
        prop_assert_eq!(c.readings, items.len() as u64);
        prop_assert_eq!(c.malformed, garbage);
        prop_assert_eq!(c.error_replies, es);
        prop_assert_eq!(c.unstable, items.iter().filter(|i| !i.0.stable).count() as u64);
    }
}

#[test]
fn the_brief_s_examples() {
    let cases: [(&str, f64, MassUnit, bool); 6] = [
        ("     12.3456 g  ", 12.3456e-3, MassUnit::Gram, true),
        ("   12.3456 g ?", 12.3456e-3, MassUnit::Gram, false),
        ("-0.0012 g", -0.0012e-3, MassUnit::Gram, true),
        ("  250.1 mg\r\n", 250.1e-6, MassUnit::Milligram, true),
        ("  0.1250 kg ?\n", 0.125, MassUnit::Kilogram, false),
        (
            "\t 3.25 oz \r",
            3.25 * 0.028_349_523_125,
            MassUnit::Ounce,
            true,
        ),
    ];
    for (line, kg, unit, stable) in cases {
        let Ok(OhausLine::Reading(r)) = parse_line(line.as_bytes()) else {
            panic!("{line:?}");
        };
        assert!(
            (r.mass_kg() - kg).abs() <= 1e-15 * kg.abs().max(1e-9),
            "{line:?}: {}",
            r.mass_kg()
        );
        assert_eq!((r.unit, r.stable), (unit, stable), "{line:?}");
    }
    assert_eq!(parse_line(b"ES\r\n"), Ok(OhausLine::ErrorReply));
    assert!(parse_line(b"Err 8.2\r\n").is_err());
}
