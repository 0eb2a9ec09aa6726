//! Choosing the compute backend at run time (burn 0.22 dispatches on the device).

use crate::error::{Error, Result};
use burn::prelude::Device;

/// A backend the user can ask for (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// burn-flex: pure-Rust CPU backend (gemm + SIMD + rayon); the default.
    #[default]
    Flex,
    /// burn-ndarray: the older CPU backend (cargo feature `ndarray`); 10-300x slower on 3-D convs.
    Ndarray,
    /// burn-wgpu on the default GPU adapter (cargo feature `wgpu`).
    Wgpu,
}

impl std::str::FromStr for Backend {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "flex" | "cpu" => Ok(Self::Flex),
            "ndarray" => Ok(Self::Ndarray),
            "wgpu" | "gpu" => Ok(Self::Wgpu),
            other => Err(Error::invalid(
                "device",
                format!("'{other}' (expected flex, ndarray or wgpu)"),
            )),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Flex => "flex",
            Self::Ndarray => "ndarray",
            Self::Wgpu => "wgpu",
        })
    }
}

impl Backend {
    /// The burn device for this backend, or an error saying which cargo feature is missing.
    pub fn device(self) -> Result<Device> {
        match self {
            Self::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            Self::Ndarray => Ok(Device::ndarray()),
            #[cfg(not(feature = "ndarray"))]
            Self::Ndarray => Err(Error::invalid(
                "device",
                "ndarray is not compiled in; rebuild with `--features ndarray`",
            )),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => Ok(Device::wgpu(burn::prelude::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Self::Wgpu => Err(Error::invalid(
                "device",
                "wgpu is not compiled in; rebuild with `--features wgpu`",
            )),
        }
    }
}
