//! What this CPU can compute, read once from `/proc/cpuinfo`: the one place that decides which
//! low-precision units exist, for `open`, `bench`, `eval` and the tests. (Kernels that pick a
//! code path at run time ask `is_x86_feature_detected!` for their own instruction set.)

use std::collections::BTreeSet;
use std::sync::OnceLock;

/// The CPU as `/proc/cpuinfo` describes its first core.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Capabilities {
    /// "model name", e.g. `AMD EPYC` or `Intel(R) Xeon(R) Platinum 8488C`.
    pub model: String,
    /// "cpu MHz" (the nominal clock as the kernel reads it), if given.
    pub mhz: Option<f64>,
    /// The "flags" line.
    pub flags: BTreeSet<String>,
    /// False where there was no cpuinfo to read (not Linux): every question below then answers
    /// as for a CPU that has the unit, so nothing is refused or warned about on a guess.
    pub known: bool,
}

impl Capabilities {
    /// This machine's, read on first use.
    pub fn detect() -> &'static Capabilities {
        static CAPS: OnceLock<Capabilities> = OnceLock::new();
        CAPS.get_or_init(|| {
            std::fs::read_to_string("/proc/cpuinfo")
                .map(|t| Self::from_cpuinfo(&t))
                .unwrap_or_default()
        })
    }

    /// Parse the text of `/proc/cpuinfo` (its first processor's fields).
    pub fn from_cpuinfo(text: &str) -> Capabilities {
        let field = |k: &str| {
            text.lines()
                .find(|l| l.split(':').next().is_some_and(|n| n.trim() == k))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        };
        let flags: BTreeSet<String> = field("flags")
            .unwrap_or_default()
            .split_whitespace()
            .map(String::from)
            .collect();
        Capabilities {
            model: field("model name").unwrap_or_else(|| "unknown CPU".into()),
            mhz: field("cpu MHz").and_then(|v| v.parse().ok()),
            known: !flags.is_empty(),
            flags,
        }
    }

    pub fn has(&self, flag: &str) -> bool {
        self.flags.contains(flag)
    }

    /// bfloat16 dot products (AMX-BF16, AVX512-BF16, or AVX-NE-CONVERT's AVX2 bf16): what
    /// OpenVINO's CPU plugin needs before it computes in bf16.
    pub fn bf16_units(&self) -> bool {
        !self.known
            || ["amx_bf16", "avx512_bf16", "avx_ne_convert"]
                .iter()
                .any(|f| self.has(f))
    }

    /// float16 arithmetic (AVX512-FP16, AMX-FP16, or AVX-NE-CONVERT): what OpenVINO's CPU
    /// plugin needs before it computes in f16.
    pub fn fp16_units(&self) -> bool {
        !self.known
            || ["avx512_fp16", "amx_fp16", "avx_ne_convert"]
                .iter()
                .any(|f| self.has(f))
    }

    /// An int8 dot product that sums in int32 (AVX512-VNNI, AVX-VNNI or AMX-INT8). Without one
    /// an x86 CPU's int8 convolutions in ONNX Runtime and OpenVINO add u8 × s8 pairs into a
    /// saturating int16 (VPMADDUBSW), which 8-bit weights overflow. True off x86.
    pub fn int8_dot_product(&self) -> bool {
        !cfg!(target_arch = "x86_64")
            || !self.known
            || ["avx512_vnni", "avx_vnni", "amx_int8"]
                .iter()
                .any(|f| self.has(f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n\
        cpu MHz\t\t: 2445.406\nflags\t\t: fpu sse2 avx fma avx2 f16c\n\nprocessor\t: 1\n";
    const XEON: &str = "model name\t: Intel(R) Xeon(R) Platinum 8488C\nflags\t\t: avx2 avx512f \
        avx512_vnni avx512_bf16 avx512_fp16 amx_bf16 amx_int8 amx_tile\n";

    #[test]
    fn units_follow_the_flags() {
        let e = Capabilities::from_cpuinfo(EPYC);
        assert_eq!(e.model, "AMD EPYC");
        assert_eq!(e.mhz, Some(2445.406));
        assert!(e.has("avx2") && !e.has("avx512f"));
        assert!(!e.bf16_units() && !e.fp16_units());
        assert_eq!(e.int8_dot_product(), !cfg!(target_arch = "x86_64"));
        let x = Capabilities::from_cpuinfo(XEON);
        assert!(x.bf16_units() && x.fp16_units() && x.int8_dot_product());
        assert_eq!(x.mhz, None);
        // nothing to read: nothing refused on a guess
        let none = Capabilities::from_cpuinfo("");
        assert!(!none.known && none.bf16_units() && none.int8_dot_product());
        assert_eq!(none.model, "unknown CPU");
    }
}
