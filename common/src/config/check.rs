//! `Fields`: the checks every section's `validate` shares, so that each error names the file
//! and the field (`<prefix><field>`) the same way. The negated comparisons are deliberate:
//! `!(x > 0.0)` also refuses NaN.

use std::fmt::Display;
use std::ops::RangeInclusive;
use std::path::Path;

use super::ConfigError;

/// The file being checked and the prefix of its fields (`""`, `"ppo."`, `"remote."`).
pub(crate) struct Fields<'a> {
    origin: &'a Path,
    prefix: &'static str,
}

impl<'a> Fields<'a> {
    pub(crate) fn new(origin: &'a Path, prefix: &'static str) -> Self {
        Self { origin, prefix }
    }

    /// The error for `field`, with `reason`.
    pub(crate) fn invalid(&self, field: &str, reason: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self.origin.to_path_buf(),
            field: format!("{}{field}", self.prefix),
            reason: reason.into(),
        }
    }

    /// Finite and above 0.
    pub(crate) fn positive(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.invalid(field, format!("must be a positive number, got {v}")))
        }
    }

    /// Finite and at least 0.
    pub(crate) fn non_negative(&self, field: &str, v: f64) -> Result<(), ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.invalid(field, format!("must be a finite number >= 0, got {v}")))
        }
    }

    /// A count of at least `min`.
    pub(crate) fn at_least(&self, field: &str, v: u64, min: u64) -> Result<(), ConfigError> {
        if v >= min {
            Ok(())
        } else {
            Err(self.invalid(field, format!("must be at least {min}, got {v}")))
        }
    }

    /// Inside `range` (a NaN float is outside every range).
    pub(crate) fn within<T: PartialOrd + Display>(
        &self,
        field: &str,
        v: T,
        range: RangeInclusive<T>,
    ) -> Result<(), ConfigError> {
        if range.contains(&v) {
            Ok(())
        } else {
            Err(self.invalid(
                field,
                format!("must lie in {}..={}, got {v}", range.start(), range.end()),
            ))
        }
    }

    /// In (0, 1), or (0, 1] when `upper_inclusive`.
    pub(crate) fn unit(
        &self,
        field: &str,
        v: f64,
        upper_inclusive: bool,
    ) -> Result<(), ConfigError> {
        let ok = v.is_finite() && v > 0.0 && (v < 1.0 || (upper_inclusive && v == 1.0));
        if ok {
            Ok(())
        } else {
            let close = if upper_inclusive { "]" } else { ")" };
            Err(self.invalid(field, format!("must lie in (0, 1{close}, got {v}")))
        }
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::Fields;

    #[test]
    fn each_check_names_the_prefixed_field_and_refuses_nan() {
        let f = Fields::new(Path::new("run.toml"), "ppo.");
        let e = f
            .positive("learning_rate", f64::NAN)
            .expect_err("NaN is not positive");
        let text = e.to_string();
        assert!(
            text.contains("run.toml") && text.contains("ppo.learning_rate"),
            "{text}"
        );
        assert!(f.positive("x", 1e-9).is_ok());
        assert!(f.positive("x", 0.0).is_err());
        assert!(f.non_negative("x", 0.0).is_ok());
        assert!(f.non_negative("x", -1e-9).is_err());
        assert!(f.at_least("x", 0, 1).is_err());
        assert!(f.within("x", 1_000u32, 1..=1_000).is_ok());
        assert!(f.within("x", 1_001u32, 1..=1_000).is_err());
        assert!(f.within("x", f64::NAN, 0.0..=1e6).is_err());
        assert!(f.unit("gamma", 1.0, true).is_ok());
        assert!(f.unit("clip", 1.0, false).is_err());
        assert!(f.unit("clip", 0.0, true).is_err());
    }
}
