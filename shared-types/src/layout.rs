//! Compile-time layout fingerprints for the samples that cross process boundaries.
//!
//! iceoryx2 0.10 only compares a payload's type name, size and alignment when a process opens a
//! service: two builds whose structs differ in field order or type but not in size would connect
//! silently and misread each other's memory. Every sample type therefore carries a fingerprint
//! of its layout (FNV-1a over each field's name, type fingerprint, offset and size) in its
//! iceoryx2 type name, so builds with different layouts refuse to connect
//! (`IncompatibleTypes`), which the IPC layer turns into a clear message.

/// A type whose memory layout has a compile-time fingerprint.
pub trait Layout {
    /// FNV-1a fingerprint of the layout.
    const LAYOUT_HASH: u64;
}

/// Const FNV-1a 64-bit hasher.
#[derive(Clone, Copy)]
pub struct Fnv(u64);

impl Fnv {
    pub const fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    pub const fn bytes(mut self, b: &[u8]) -> Self {
        let mut i = 0;
        while i < b.len() {
            self.0 ^= b[i] as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
            i += 1;
        }
        self
    }
    pub const fn str(self, s: &str) -> Self {
        self.bytes(s.as_bytes()).bytes(&[0xff])
    }
    pub const fn u64(self, v: u64) -> Self {
        self.bytes(&v.to_le_bytes())
    }
    pub const fn finish(self) -> u64 {
        self.0
    }
}

impl Default for Fnv {
    fn default() -> Self {
        Self::new()
    }
}

macro_rules! primitive_layout {
    ($($t:ty),*) => {$(
        impl Layout for $t {
            const LAYOUT_HASH: u64 = Fnv::new()
                .str(stringify!($t))
                .u64(core::mem::size_of::<$t>() as u64)
                .finish();
        }
    )*};
}
primitive_layout!(u8, u16, u32, u64, i8, i16, i32, i64, f32, f64);

impl<T: Layout, const N: usize> Layout for [T; N] {
    const LAYOUT_HASH: u64 = Fnv::new().str("array").u64(T::LAYOUT_HASH).u64(N as u64).finish();
}

/// A fixed buffer holding a type name built at compile time.
pub struct NameBuf {
    bytes: [u8; 96],
    len: usize,
}

impl NameBuf {
    /// `"<prefix>_<16 hex digits of hash>"`.
    pub const fn new(prefix: &str, hash: u64) -> Self {
        let p = prefix.as_bytes();
        assert!(p.len() + 17 <= 96, "type name prefix too long");
        let mut bytes = [0u8; 96];
        let mut i = 0;
        while i < p.len() {
            bytes[i] = p[i];
            i += 1;
        }
        bytes[i] = b'_';
        i += 1;
        let mut d = 0;
        while d < 16 {
            let nibble = ((hash >> (60 - 4 * d)) & 0xf) as u8;
            bytes[i] = if nibble < 10 { b'0' + nibble } else { b'a' + nibble - 10 };
            i += 1;
            d += 1;
        }
        NameBuf { bytes, len: i }
    }

    pub const fn as_str(&self) -> &str {
        match core::str::from_utf8(self.bytes.split_at(self.len).0) {
            Ok(s) => s,
            Err(_) => panic!("type name is not UTF-8"),
        }
    }
}

#[doc(hidden)]
pub const fn assert_zero_copy_send<T: iceoryx2::prelude::ZeroCopySend>() {}

/// Defines a `#[repr(C)]`, `Copy`, `ZeroCopySend` sample type whose iceoryx2 type name is
/// `backdrive::<Name>_v<abi>_<layout hash>`.
#[macro_export]
macro_rules! sample_type {
    (
        $(#[$meta:meta])*
        pub struct $name:ident (abi $abi:literal) {
            $( $(#[$fmeta:meta])* pub $field:ident : $fty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq, Default)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $fty ),*
        }

        impl $crate::layout::Layout for $name {
            const LAYOUT_HASH: u64 = {
                #[allow(unused_mut)]
                let mut h = $crate::layout::Fnv::new()
                    .str(stringify!($name))
                    .u64($abi)
                    .u64(core::mem::size_of::<$name>() as u64)
                    .u64(core::mem::align_of::<$name>() as u64);
                $(
                    h = h.str(stringify!($field))
                        .u64(<$fty as $crate::layout::Layout>::LAYOUT_HASH)
                        .u64(core::mem::offset_of!($name, $field) as u64)
                        .u64(core::mem::size_of::<$fty>() as u64);
                )*
                h.finish()
            };
        }

        impl $name {
            /// The iceoryx2 type name, carrying the ABI version and layout fingerprint.
            pub const TYPE_NAME: &'static str = $crate::layout::NameBuf::new(
                concat!("backdrive::", stringify!($name), "_v", stringify!($abi)),
                <$name as $crate::layout::Layout>::LAYOUT_HASH,
            )
            .as_str();
        }

        // SAFETY: `#[repr(C)]`, every field is itself `ZeroCopySend` (checked below), no
        // pointers; the type name pins the layout.
        unsafe impl iceoryx2::prelude::ZeroCopySend for $name {
            unsafe fn type_name() -> &'static str {
                Self::TYPE_NAME
            }
        }

        const _: () = {
            $( $crate::layout::assert_zero_copy_send::<$fty>(); )*
        };
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    crate::sample_type! {
        pub struct A (abi 1) { pub x: u64, pub y: f64 }
    }
    mod other {
        crate::sample_type! {
            /// Same name, size and alignment as `A`, different field order.
            pub struct A (abi 1) { pub y: f64, pub x: u64 }
        }
    }

    #[test]
    fn reordered_fields_change_the_type_name() {
        assert_eq!(core::mem::size_of::<A>(), core::mem::size_of::<other::A>());
        assert_ne!(A::TYPE_NAME, other::A::TYPE_NAME);
        assert!(A::TYPE_NAME.starts_with("backdrive::A_v1_"));
        assert_eq!(A::TYPE_NAME.len(), "backdrive::A_v1_".len() + 16);
    }

    #[test]
    fn array_length_is_part_of_the_hash() {
        assert_ne!(<[u64; 2]>::LAYOUT_HASH, <[u64; 3]>::LAYOUT_HASH);
        assert_ne!(<[u64; 2]>::LAYOUT_HASH, <[i64; 2]>::LAYOUT_HASH);
    }
}
