//! The core's enums as they are named in files and on the command line: each lists its
//! choices once ([`Choice`]), and one parse ([`parse`]) with one error
//! ([`UnknownChoice`]) serves them all, so the CLI turns every enum into an argument the
//! same way and the core's types carry no CLI library.

/// An enum with a fixed set of named choices.
pub trait Choice: Sized + Copy + 'static {
    /// What a choice is called in messages ("controller", "axis", …).
    const WHAT: &'static str;
    /// Every choice, in the order they are listed.
    const ALL: &'static [Self];
    /// The choice's name (lower case).
    fn name(self) -> &'static str;

    /// A line on what the choice does (for `--help`), if it needs one.
    fn help(self) -> &'static str {
        ""
    }

    /// Other names that parse to this choice (an old name kept working).
    fn aliases(self) -> &'static [&'static str] {
        &[]
    }
}

/// A name that is none of the choices.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{value}`: expected {expected}")]
pub struct UnknownChoice {
    /// What was being chosen.
    pub what: &'static str,
    /// The name given.
    pub value: String,
    /// The choices, as "a, b or c".
    pub expected: String,
}

/// The choice named `s` (case-insensitive).
pub fn parse<T: Choice>(s: &str) -> Result<T, UnknownChoice> {
    T::ALL
        .iter()
        .copied()
        .find(|c| {
            let s = s.trim();
            c.name().eq_ignore_ascii_case(s)
                || c.aliases().iter().any(|a| a.eq_ignore_ascii_case(s))
        })
        .ok_or_else(|| UnknownChoice {
            what: T::WHAT,
            value: s.to_owned(),
            expected: listed(T::ALL.iter().map(|c| c.name())),
        })
}

/// The names of `T`'s choices.
pub fn names<T: Choice>() -> impl Iterator<Item = &'static str> {
    T::ALL.iter().map(|c| c.name())
}

/// "a, b or c".
fn listed(names: impl Iterator<Item = &'static str>) -> String {
    let names: Vec<&str> = names.collect();
    match names.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
        Some((last, _)) => (*last).to_owned(),
        None => String::new(),
    }
}

/// Implements `FromStr` through [`parse`] for each type.
macro_rules! from_str_by_choice {
    ($($ty:ty),*) => {$(
        impl std::str::FromStr for $ty {
            type Err = $crate::choice::UnknownChoice;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                $crate::choice::parse(s)
            }
        }
    )*};
}
pub(crate) use from_str_by_choice;

/// Makes an enum with an inherent `name(self)` a [`Choice`] (and `FromStr` through it).
macro_rules! named_choice {
    ($ty:ty, $what:literal, $all:expr, aliases) => {
        impl $crate::choice::Choice for $ty {
            const WHAT: &'static str = $what;
            const ALL: &'static [Self] = $all;
            fn name(self) -> &'static str {
                <$ty>::name(self)
            }
            fn aliases(self) -> &'static [&'static str] {
                <$ty>::aliases(self)
            }
        }

        $crate::choice::from_str_by_choice!($ty);
    };
    ($ty:ty, $what:literal, $all:expr) => {
        impl $crate::choice::Choice for $ty {
            const WHAT: &'static str = $what;
            const ALL: &'static [Self] = $all;
            fn name(self) -> &'static str {
                <$ty>::name(self)
            }
        }

        $crate::choice::from_str_by_choice!($ty);
    };
}
pub(crate) use named_choice;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mode;

    #[test]
    fn a_name_parses_in_any_case_and_an_unknown_one_lists_the_choices() {
        assert_eq!(parse::<Mode>("Composite"), Ok(Mode::Composite));
        assert_eq!(parse::<Mode>("pid"), Ok(Mode::Feedback));
        let e = parse::<Mode>("lqr").unwrap_err();
        assert_eq!(
            e.to_string(),
            "unknown controller `lqr`: expected open, ff, feedback, composite, dynamic-ff or dynamic"
        );
    }
}
