//! The running kernel's build configuration: `/proc/config.gz` (CONFIG_IKCONFIG_PROC),
//! decompressed with flate2, else `/boot/config-<release>`.

use crate::sys::{Fs, HostFileError};
use flate2::read::GzDecoder;
use std::collections::BTreeMap;
use std::io::Read;

/// Where the config was read from, and its `CONFIG_*` keys.
pub(crate) type KConfig = (String, BTreeMap<String, String>);

/// Decompressed size above which `/proc/config.gz` is refused (a real one is ~150 KiB).
const MAX_CONFIG_BYTES: u64 = 64 << 20;

/// Kernel config text to a map; "# CONFIG_X is not set" becomes "n".
pub(crate) fn parse_kconfig(s: &str) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    for line in s.lines() {
        let line = line.trim();
        if let Some(name) = line.strip_prefix("# ").and_then(|r| r.strip_suffix(" is not set")) {
            m.insert(name.to_string(), "n".to_string());
        } else if line.starts_with("CONFIG_") {
            if let Some((k, v)) = line.split_once('=') {
                m.insert(k.to_string(), v.trim_matches('"').to_string());
            }
        }
    }
    m
}

/// Why a gzip stream could not be decompressed.
#[derive(Debug)]
pub(crate) enum GunzipError {
    /// Not gzip, truncated, or a bad CRC32/size trailer (flate2's error), or a read error.
    Corrupt(std::io::Error),
    /// The decompressed text is larger than `max` bytes.
    TooLarge { max: u64 },
}

impl std::fmt::Display for GunzipError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GunzipError::Corrupt(e) => write!(f, "{e}"),
            GunzipError::TooLarge { max } => write!(f, "decompressed size larger than {max} bytes"),
        }
    }
}

impl std::error::Error for GunzipError {}

/// Why `/proc/config.gz` gave no config.
#[derive(Debug)]
pub(crate) enum ProcConfigError {
    /// It could not be opened (typically absent: no CONFIG_IKCONFIG_PROC).
    Open(HostFileError),
    /// It is not a valid gzip stream of a sane size.
    Gunzip(GunzipError),
}

impl std::fmt::Display for ProcConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ProcConfigError::Open(e) => write!(f, "{e}"),
            ProcConfigError::Gunzip(e) => write!(f, "/proc/config.gz: {e}"),
        }
    }
}

/// Why neither source of the kernel config could be read: both reasons.
#[derive(Debug)]
pub(crate) struct KConfigError {
    pub(crate) proc_config: ProcConfigError,
    pub(crate) boot_config: HostFileError,
}

impl std::fmt::Display for KConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}; {}", self.proc_config, self.boot_config)
    }
}

impl std::error::Error for KConfigError {}

/// Decompresses the first member of a gzip stream (flate2 checks the CRC32 and the size in the
/// trailer), refusing more than `max` output bytes.
fn gunzip_max(r: impl Read, max: u64) -> Result<Vec<u8>, GunzipError> {
    let mut out = Vec::new();
    GzDecoder::new(r).take(max + 1).read_to_end(&mut out).map_err(GunzipError::Corrupt)?;
    if out.len() as u64 > max {
        return Err(GunzipError::TooLarge { max });
    }
    Ok(out)
}

fn gunzip(r: impl Read) -> Result<Vec<u8>, GunzipError> {
    gunzip_max(r, MAX_CONFIG_BYTES)
}

/// The kernel config, or why neither source could be read (both reasons).
pub(crate) fn load_kconfig(fs: &Fs, release: &str) -> Result<KConfig, KConfigError> {
    let proc_config = match fs.open("/proc/config.gz") {
        Ok(f) => match gunzip(f) {
            Ok(text) => return Ok(("/proc/config.gz".into(), parse_kconfig(&String::from_utf8_lossy(&text)))),
            Err(e) => ProcConfigError::Gunzip(e),
        },
        Err(e) => ProcConfigError::Open(e),
    };
    let boot = format!("/boot/config-{release}");
    match fs.read(&boot) {
        Ok(s) => Ok((boot, parse_kconfig(&s))),
        Err(boot_config) => Err(KConfigError { proc_config, boot_config }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::Tree;
    use flate2::write::GzEncoder;
    use flate2::{Compression, GzBuilder};
    use std::io::Write;

    const RELEASE: &str = "6.12.0-test";

    /// A kernel config as `make` writes it: comments, `=y`/`=m`, numbers, quoted strings,
    /// "is not set" lines, and repeats far apart (back-references beyond 4 KiB).
    fn config_text() -> String {
        let mut s = String::from(
            "#\n# Automatically generated file; DO NOT EDIT.\n# Linux/x86 6.12.0 Kernel Configuration\n#\n",
        );
        s.push_str("CONFIG_CC_VERSION_TEXT=\"gcc (Debian 14.2.0-19) 14.2.0\"\nCONFIG_LOCALVERSION=\"\"\n");
        s.push_str("CONFIG_PREEMPT_RT=y\n# CONFIG_PREEMPT_NONE is not set\nCONFIG_HZ=1000\nCONFIG_NO_HZ_FULL=y\n");
        for i in 0..400u32 {
            s.push_str(&format!("CONFIG_OPTION_{}={}\n", (i * 7919) % 1009, ["y", "m", "n"][(i * i % 3) as usize]));
        }
        // The first ~1500 bytes again, whole lines: the same keys with the same values.
        let head = s[..=s[..1500].rfind('\n').unwrap()].to_string();
        // The last line is a key found nowhere else, so a lost tail shows.
        s + &head + "# CONFIG_KASAN is not set\n"
    }

    fn gzip_with_flate2(text: &str) -> Vec<u8> {
        // FNAME and MTIME in the header, like `gzip` and the kernel's own config.gz.
        let mut e = GzBuilder::new().filename("config").mtime(1_700_000_000).write(Vec::new(), Compression::best());
        e.write_all(text.as_bytes()).unwrap();
        e.finish().unwrap()
    }

    /// The keys of [`config_text`]: 6 named ones, 400 distinct `CONFIG_OPTION_<n>` (n = 856·i mod
    /// the prime 1009), and `CONFIG_KASAN`.
    fn assert_config_keys(k: &BTreeMap<String, String>) {
        assert_eq!(k.get("CONFIG_PREEMPT_RT").map(String::as_str), Some("y"));
        assert_eq!(k.get("CONFIG_PREEMPT_NONE").map(String::as_str), Some("n"));
        assert_eq!(k.get("CONFIG_KASAN").map(String::as_str), Some("n"));
        assert_eq!(k.get("CONFIG_HZ").map(String::as_str), Some("1000"));
        assert_eq!(k.get("CONFIG_LOCALVERSION").map(String::as_str), Some(""));
        assert_eq!(k.get("CONFIG_CC_VERSION_TEXT").map(String::as_str), Some("gcc (Debian 14.2.0-19) 14.2.0"));
        // i = 1: 7919 % 1009 = 856, 1 % 3 = 1 -> "m".
        assert_eq!(k.get("CONFIG_OPTION_856").map(String::as_str), Some("m"));
        assert_eq!(k.len(), 6 + 400 + 1);
    }

    #[test]
    fn kconfig_text_parsing() {
        let k = parse_kconfig(
            "CONFIG_PREEMPT_RT=y\n# CONFIG_PREEMPT_NONE is not set\nCONFIG_HZ=1000\nCONFIG_X=\"a b\"\njunk\n",
        );
        assert_eq!(k.get("CONFIG_PREEMPT_RT").map(String::as_str), Some("y"));
        assert_eq!(k.get("CONFIG_PREEMPT_NONE").map(String::as_str), Some("n"));
        assert_eq!(k.get("CONFIG_HZ").map(String::as_str), Some("1000"));
        assert_eq!(k.get("CONFIG_X").map(String::as_str), Some("a b"));
        assert_eq!(k.len(), 4);
    }

    #[test]
    fn config_gz_made_by_flate2_is_read_into_config_keys() {
        let text = config_text();
        assert!(text.len() > 8192, "{}", text.len());
        let t = Tree::new(&[]);
        t.write("/proc/config.gz", &gzip_with_flate2(&text));
        // A /boot config that disagrees: /proc/config.gz (the running kernel's) wins.
        t.write(&format!("/boot/config-{RELEASE}"), b"# CONFIG_PREEMPT_RT is not set\n");
        let (src, k) = load_kconfig(&t.fs(), RELEASE).unwrap();
        assert_eq!(src, "/proc/config.gz");
        assert_config_keys(&k);
        // The plain default encoder (no FNAME) too.
        let mut e = GzEncoder::new(Vec::new(), Compression::fast());
        e.write_all(text.as_bytes()).unwrap();
        t.write("/proc/config.gz", &e.finish().unwrap());
        assert_config_keys(&load_kconfig(&t.fs(), RELEASE).unwrap().1);
    }

    #[test]
    fn config_gz_made_by_gzip_is_read_into_config_keys() {
        let text = config_text();
        let child = std::process::Command::new("gzip")
            .args(["-9", "-c"])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn();
        let mut child = match child {
            Ok(c) => c,
            Err(e) => {
                eprintln!("skipped: cannot run gzip ({e}); the flate2-made stream is tested without it");
                return;
            }
        };
        child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "gzip -9 -c: {}", out.status);
        let t = Tree::new(&[]);
        t.write("/proc/config.gz", &out.stdout);
        let (src, k) = load_kconfig(&t.fs(), RELEASE).unwrap();
        assert_eq!(src, "/proc/config.gz");
        assert_config_keys(&k);
    }

    #[test]
    fn broken_config_gz_falls_back_to_boot_config_and_says_why() {
        let gz = gzip_with_flate2(&config_text());
        let n = gz.len();
        let mut crc = gz.clone();
        crc[n - 8] ^= 1; // CRC32 of the trailer
        let mut size = gz.clone();
        size[n - 1] ^= 1; // ISIZE of the trailer
        let mut body = gz.clone();
        body[n / 2] ^= 0x55; // inside the deflate data
        let cases: [(&str, &[u8]); 7] = [
            ("empty", b""),
            ("not gzip", b"CONFIG_PREEMPT_RT=y\nnot compressed at all\n"),
            ("truncated header", &gz[..6]),
            ("truncated body", &gz[..n / 2]),
            ("no trailer", &gz[..n - 8]),
            ("bad CRC", &crc),
            ("bad size", &size),
        ];
        for (what, bytes) in cases.iter().copied().chain([("corrupt body", &body[..])]) {
            let t = Tree::new(&[]);
            t.write("/proc/config.gz", bytes);
            let e = load_kconfig(&t.fs(), RELEASE).expect_err(what).to_string();
            assert!(e.starts_with("/proc/config.gz: "), "{what}: {e}");
            assert!(e.ends_with(&format!("; /boot/config-{RELEASE} absent")), "{what}: {e}");
            t.write(&format!("/boot/config-{RELEASE}"), b"CONFIG_PREEMPT_RT=y\nCONFIG_HZ=250\n");
            let (src, k) = load_kconfig(&t.fs(), RELEASE).unwrap_or_else(|e| panic!("{what}: {e}"));
            assert_eq!(src, format!("/boot/config-{RELEASE}"), "{what}");
            assert_eq!(k.get("CONFIG_HZ").map(String::as_str), Some("250"), "{what}");
        }
    }

    #[test]
    fn no_kernel_config_anywhere_names_both_sources() {
        let t = Tree::new(&[]);
        assert_eq!(
            load_kconfig(&t.fs(), RELEASE).unwrap_err().to_string(),
            format!("/proc/config.gz absent; /boot/config-{RELEASE} absent")
        );
    }

    #[test]
    fn decompressed_size_is_bounded() {
        let text = config_text();
        let gz = gzip_with_flate2(&text);
        assert_eq!(gunzip_max(&gz[..], text.len() as u64).unwrap(), text.as_bytes());
        let e = gunzip_max(&gz[..], text.len() as u64 - 1).unwrap_err();
        assert!(matches!(e, GunzipError::TooLarge { .. }), "{e:?}");
        assert!(e.to_string().contains("larger than"), "{e}");
    }

    #[test]
    fn gunzip_matches_zcat_on_this_host() {
        let f = match std::fs::File::open("/proc/config.gz") {
            Ok(f) => f,
            Err(e) => {
                eprintln!("skipped: cannot read /proc/config.gz ({e}); the kernel has no IKCONFIG_PROC");
                return;
            }
        };
        let out = match std::process::Command::new("zcat").arg("/proc/config.gz").output() {
            Ok(out) => out,
            Err(e) => {
                eprintln!("skipped: cannot run zcat ({e})");
                return;
            }
        };
        if !out.status.success() {
            eprintln!("skipped: zcat /proc/config.gz failed ({})", out.status);
            return;
        }
        let text = gunzip(f).unwrap();
        assert_eq!(text, out.stdout);
        // And the checks see it: the running kernel's config has its CONFIG_ keys.
        let (src, k) = load_kconfig(&Fs::real(), "unused-release").unwrap();
        assert_eq!(src, "/proc/config.gz");
        assert!(k.len() > 100 && k.keys().all(|key| key.starts_with("CONFIG_")), "{} keys", k.len());
    }
}
