//! Which keys a `key = value` override may reach: the one place that decides
//! ([`check_set_key`]), for every entry point of an override.
//!
//! An override has one of two origins ([`SetOrigin`]):
//!
//! * **the owner's `launch.toml`**: `[swap] set` (a scheduled swap) and the launcher handing
//!   those, or a client's already checked ones, to the estimator process it starts
//!   (`backdrive stage --set`). Any [`swappable_key`], the [test hooks](TEST_HOOK_KEYS)
//!   included: the tests reach the hooks this way, and only this way (a `launch.toml` the
//!   test writes; there is no environment variable or flag that opens them to a `--set`).
//! * **a user's `--set`**: `backdrive replay RUN --set`, `backdrive swap --set` (checked by
//!   the command before it calls the launcher, and again by the launcher for a request on
//!   the control socket) and the preflight replay of `backdrive swap --preflight`. One plain
//!   `estimator.<parameter>`: not the estimator's scheduling (`stages.estimator.*`) and never
//!   a test hook. A refused key is a bad argument: exit 2, naming the key.

/// The test-only keys: fault injections that exist to exercise the supervision, the
/// plausibility checks and the hot-swap's rollback, never set on a robot. A key equal to one of
/// these, or inside one (a table: `hardware.ethercat.sim_fault.at_s`), is a test hook. They are
/// set in a `launch.toml` only; a user's `--set` never reaches them ([`check_set_key`]).
pub const TEST_HOOK_KEYS: &[&str] = &[
    "estimator.inject_fault",
    "estimator.inject_after_cycles",
    "plant.encoder_jump_rad",
    "plant.encoder_jump_at_s",
    "plant.torque_encoder.inc_drift_nm_per_s",
    "plant.torque_encoder.abs_bias_nm",
    "plant.torque_encoder.miscount_counts",
    "plant.torque_encoder.miscount_at_s",
    "hardware.ethercat.sim_fault",
];

/// Whether `key` is one of the [`TEST_HOOK_KEYS`] or a key inside one of them.
pub fn is_test_hook(key: &str) -> bool {
    TEST_HOOK_KEYS.iter().any(|h| key == *h || key.strip_prefix(h).is_some_and(|rest| rest.starts_with('.')))
}

/// Where a `key = value` override comes from (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetOrigin {
    /// The owner's `launch.toml` (`[swap] set`), as the launcher passes it on.
    LaunchToml,
    /// A user's `--set` (command line or control socket).
    User,
}

/// Why an override's key is refused ([`check_set_key`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeyRefusal {
    /// One of the [`TEST_HOOK_KEYS`], from a user.
    TestHook { key: String },
    /// A `stages.*` key, from a user.
    Scheduling { key: String },
    /// A key no override may change: not an `estimator.<parameter>` (nor, from the owner's
    /// `launch.toml`, a `stages.estimator.*` key).
    NotEstimator { key: String, origin: SetOrigin },
}

impl KeyRefusal {
    /// The refused key.
    pub fn key(&self) -> &str {
        match self {
            KeyRefusal::TestHook { key } | KeyRefusal::Scheduling { key } | KeyRefusal::NotEstimator { key, .. } => key,
        }
    }

    /// Why, without the key.
    pub fn reason(&self) -> &'static str {
        match self {
            KeyRefusal::TestHook { .. } => {
                "is a test hook (a fault-injection hook): it can be set in launch.toml only, never with --set"
            }
            KeyRefusal::Scheduling { .. } => {
                "the estimator's scheduling (priority, core) can be set in launch.toml only"
            }
            KeyRefusal::NotEstimator { origin: SetOrigin::User, .. } => {
                "a --set may change only estimator.<parameter> keys (the estimator's own parameters)"
            }
            KeyRefusal::NotEstimator { origin: SetOrigin::LaunchToml, .. } => {
                "a swap may change only estimator.* and stages.estimator.* keys"
            }
        }
    }
}

impl std::fmt::Display for KeyRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "key `{}`: {}", self.key(), self.reason())
    }
}

impl std::error::Error for KeyRefusal {}

/// The keys a scheduled hot-swap (`[swap] set` in `launch.toml`) may change: the estimator's
/// own, its scheduling and its test hooks included.
pub fn swappable_key(key: &str) -> bool {
    key.starts_with("estimator.") || key.starts_with("stages.estimator.")
}

/// The one decision: may an override of `origin` change `key`?
pub fn check_set_key(key: &str, origin: SetOrigin) -> Result<(), KeyRefusal> {
    let key = key.trim();
    let owned = || key.to_string();
    match origin {
        SetOrigin::LaunchToml if swappable_key(key) => Ok(()),
        SetOrigin::LaunchToml => Err(KeyRefusal::NotEstimator { key: owned(), origin }),
        SetOrigin::User if is_test_hook(key) => Err(KeyRefusal::TestHook { key: owned() }),
        SetOrigin::User if key.starts_with("stages.") => Err(KeyRefusal::Scheduling { key: owned() }),
        SetOrigin::User => {
            let plain = key.strip_prefix("estimator.").is_some_and(|name| {
                !name.is_empty() && name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
            });
            if plain {
                Ok(())
            } else {
                Err(KeyRefusal::NotEstimator { key: owned(), origin })
            }
        }
    }
}

/// The key of a `key = value` override (the whole text if it has no `=`).
pub fn key_of_set(set: &str) -> &str {
    set.split_once('=').map_or(set, |(k, _)| k).trim()
}

/// [`check_set_key`] of each override's key.
pub fn check_sets(sets: &[String], origin: SetOrigin) -> Result<(), KeyRefusal> {
    sets.iter().try_for_each(|s| check_set_key(key_of_set(s), origin))
}

/// The keys a `backdrive swap --set` on the control socket may change: `check_set_key(key,
/// SetOrigin::User)` is `Ok`.
pub fn client_settable_key(key: &str) -> bool {
    check_set_key(key, SetOrigin::User).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every test hook of the configuration is refused to a user, whatever its spelling
    /// inside a table; the owner's launch.toml keeps the estimator's (tests use them).
    #[test]
    fn a_user_never_reaches_a_test_hook() {
        for k in TEST_HOOK_KEYS.iter().copied().chain(["hardware.ethercat.sim_fault.at_s", " estimator.inject_fault "])
        {
            assert!(
                matches!(check_set_key(k, SetOrigin::User), Err(KeyRefusal::TestHook { .. })),
                "{k} must be refused as a test hook"
            );
        }
        let e = check_set_key("estimator.inject_fault", SetOrigin::User).unwrap_err().to_string();
        assert!(e.contains("`estimator.inject_fault`") && e.contains("test hook"), "{e}");
        assert!(!is_test_hook("estimator.inject_faultx") && !is_test_hook("estimator.observer_gain_per_s"));
        assert!(check_set_key("estimator.inject_fault", SetOrigin::LaunchToml).is_ok());
        assert!(check_set_key("stages.estimator.priority", SetOrigin::LaunchToml).is_ok());
        assert!(check_set_key("plant.encoder_jump_rad", SetOrigin::LaunchToml).is_err());
    }

    #[test]
    fn a_user_sets_one_plain_estimator_parameter() {
        for k in ["estimator.observer_gain_per_s", "estimator.offset_map", "estimator.fusion"] {
            assert_eq!(check_set_key(k, SetOrigin::User), Ok(()), "{k}");
        }
        for (k, scheduling) in [
            ("stages.estimator.priority", true),
            ("stages.estimator.core", true),
            ("pipeline.period_us", false),
            ("estimator.", false),
            ("estimator", false),
            ("estimator.x.y", false),
            ("estimator.\"inject_fault\"", false),
        ] {
            let e = check_set_key(k, SetOrigin::User).unwrap_err();
            assert_eq!(matches!(e, KeyRefusal::Scheduling { .. }), scheduling, "{k}: {e}");
        }
        assert_eq!(key_of_set(" estimator.inject_fault = abort"), "estimator.inject_fault");
        assert!(check_sets(&["estimator.fusion=true".into(), "estimator.inject_fault=nan".into()], SetOrigin::User)
            .is_err());
    }
}
