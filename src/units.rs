//! Declared input units and their conversion to SI, done once at the edge.
//!
//! Input files carry numbers in the units the user declares (`length_unit`, `stress_unit`,
//! `force_unit`); grainforce never guesses them. Everything inside the library is SI
//! (m, Pa, N, m³).

use std::fmt;
use std::str::FromStr;

/// An error in a unit name or a quantity with its unit.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum UnitError {
    /// The unit name is not one grainforce knows.
    #[error("unknown {kind} unit '{found}': expected one of {expected}")]
    Unknown {
        /// "length", "stress" or "force".
        kind: &'static str,
        /// What was given.
        found: String,
        /// The accepted names.
        expected: &'static str,
    },
    /// A quantity such as `6.5um` could not be read.
    #[error("cannot read the {kind} '{found}': expected a number followed by a unit ({expected}), e.g. {example}")]
    BadQuantity {
        /// "length", …
        kind: &'static str,
        /// What was given.
        found: String,
        /// The accepted unit names.
        expected: &'static str,
        /// An example of the expected form.
        example: &'static str,
    },
}

macro_rules! unit_enum {
    ($(#[$doc:meta])* $name:ident, $kind:literal, $expected:literal, { $($(#[$vdoc:meta])* $var:ident = $($text:literal)|+ => $factor:expr),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name { $($(#[$vdoc])* $var),+ }

        impl $name {
            /// The factor that converts a value in this unit to SI.
            pub fn to_si(self) -> f64 {
                match self { $($name::$var => $factor),+ }
            }
            /// The canonical name of the unit.
            pub fn name(self) -> &'static str {
                match self { $($name::$var => [$($text),+][0]),+ }
            }
            /// The accepted unit names, for messages.
            pub const EXPECTED: &'static str = $expected;
        }

        impl FromStr for $name {
            type Err = UnitError;
            fn from_str(s: &str) -> Result<Self, UnitError> {
                match s.trim() {
                    $($($text)|+ => Ok($name::$var),)+
                    other => Err(UnitError::Unknown { kind: $kind, found: other.to_string(), expected: $expected }),
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

unit_enum!(
    /// A unit of length.
    LengthUnit, "length", "m, mm, um (or µm), nm", {
        /// metre
        M = "m" => 1.0,
        /// millimetre
        Mm = "mm" => 1e-3,
        /// micrometre
        Um = "um" | "µm" | "μm" | "micron" => 1e-6,
        /// nanometre
        Nm = "nm" => 1e-9,
    }
);

unit_enum!(
    /// A unit of stress (and of elastic stiffness).
    StressUnit, "stress", "Pa, kPa, MPa, GPa", {
        /// pascal
        Pa = "Pa" => 1.0,
        /// kilopascal
        KPa = "kPa" => 1e3,
        /// megapascal
        MPa = "MPa" => 1e6,
        /// gigapascal
        GPa = "GPa" => 1e9,
    }
);

unit_enum!(
    /// A unit of force.
    ForceUnit, "force", "N, kN, mN", {
        /// newton
        N = "N" => 1.0,
        /// kilonewton
        KN = "kN" => 1e3,
        /// millinewton
        MN = "mN" => 1e-3,
    }
);

/// Declared units of one set of input files.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputUnits {
    /// Unit of positions and lengths.
    pub length: LengthUnit,
    /// Unit of stresses.
    pub stress: StressUnit,
    /// Unit of forces.
    pub force: ForceUnit,
}

impl Default for InputUnits {
    /// SI: m, Pa, N.
    fn default() -> Self {
        InputUnits { length: LengthUnit::M, stress: StressUnit::Pa, force: ForceUnit::N }
    }
}

impl InputUnits {
    /// Factor from the declared length unit to m.
    pub fn length(&self) -> f64 {
        self.length.to_si()
    }
    /// Factor from the declared volume unit (length³) to m³.
    pub fn volume(&self) -> f64 {
        self.length.to_si().powi(3)
    }
    /// Factor from the declared area unit (length²) to m².
    pub fn area(&self) -> f64 {
        self.length.to_si().powi(2)
    }
    /// Factor from the declared stress unit to Pa.
    pub fn stress(&self) -> f64 {
        self.stress.to_si()
    }
    /// Factor from the declared force unit to N.
    pub fn force(&self) -> f64 {
        self.force.to_si()
    }
}

/// Reads a length with its unit, such as `6.5um`, `1e-5m` or `0.0065 mm`, and returns metres.
pub fn parse_length(s: &str) -> Result<f64, UnitError> {
    let bad = || UnitError::BadQuantity {
        kind: "length",
        found: s.to_string(),
        expected: LengthUnit::EXPECTED,
        example: "6.5um",
    };
    let t = s.trim();
    let split = t
        .char_indices()
        .find(|&(i, c)| c.is_alphabetic() && !is_exponent(t, i) || c == 'µ' || c == 'μ')
        .map(|(i, _)| i)
        .ok_or_else(bad)?;
    let (num, unit) = t.split_at(split);
    let value: f64 = num.trim().parse().map_err(|_| bad())?;
    let unit: LengthUnit = unit.trim().parse().map_err(|_| bad())?;
    if !value.is_finite() {
        return Err(bad());
    }
    Ok(value * unit.to_si())
}

/// Whether the `e`/`E` at byte `i` of `t` is a number's exponent (`1e-5m`), not a unit.
fn is_exponent(t: &str, i: usize) -> bool {
    let b = t.as_bytes();
    if b[i] != b'e' && b[i] != b'E' {
        return false;
    }
    let before = i > 0 && (b[i - 1].is_ascii_digit() || b[i - 1] == b'.');
    let after = b.get(i + 1).is_some_and(|&c| c.is_ascii_digit() || c == b'-' || c == b'+');
    before && after
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_with_units() {
        assert!((parse_length("6.5um").unwrap() - 6.5e-6).abs() < 1e-20);
        assert!((parse_length("1e-5m").unwrap() - 1e-5).abs() < 1e-20);
        assert!((parse_length("0.0065mm").unwrap() - 6.5e-6).abs() < 1e-20);
        assert!((parse_length("2 µm").unwrap() - 2e-6).abs() < 1e-20);
        assert!(parse_length("6.5").is_err());
        assert!(parse_length("6.5 furlong").is_err());
        assert!(parse_length("um").is_err());
    }

    #[test]
    fn unit_names() {
        assert_eq!("MPa".parse::<StressUnit>().unwrap().to_si(), 1e6);
        assert_eq!("kN".parse::<ForceUnit>().unwrap().to_si(), 1e3);
        assert_eq!("µm".parse::<LengthUnit>().unwrap(), LengthUnit::Um);
        let e = "mpa".parse::<StressUnit>().unwrap_err();
        assert!(e.to_string().contains("unknown stress unit 'mpa'"));
    }
}
