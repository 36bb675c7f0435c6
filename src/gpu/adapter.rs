//! Adapter choice: an explicit preference ([`AdapterPreference`], with the `D3F_ADAPTER`
//! override), and an error that lists every adapter found when none matches.

use crate::kernel::{AdapterPreference, GpuError};

/// One line per adapter: name, type, backend, driver.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?}, driver {} {})", info.name, info.device_type, info.backend, info.driver, info.driver_info)
}

/// A new instance over every native backend (the `WGPU_BACKEND` variable narrows it).
pub fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// Every adapter the instance can see.
pub fn enumerate(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
}

fn is_hardware(info: &wgpu::AdapterInfo) -> bool {
    matches!(
        info.device_type,
        wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu | wgpu::DeviceType::VirtualGpu
    )
}

/// The best adapter for `preference`: discrete before integrated before virtual, Vulkan or the
/// platform's native backend before others.
pub fn choose(instance: &wgpu::Instance, preference: AdapterPreference) -> Result<wgpu::Adapter, GpuError> {
    let adapters = enumerate(instance);
    let rank = |a: &wgpu::Adapter| {
        let info = a.get_info();
        let kind = match info.device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        let backend = if matches!(info.backend, wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12) {
            0
        } else {
            1
        };
        (kind, backend)
    };
    let found: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
    adapters
        .into_iter()
        .filter(|a| {
            let info = a.get_info();
            match preference {
                AdapterPreference::Hardware => is_hardware(&info),
                AdapterPreference::Software => info.device_type == wgpu::DeviceType::Cpu,
                AdapterPreference::Any => true,
            }
        })
        .min_by_key(rank)
        .ok_or(GpuError::NoAdapter { preference, found })
}

/// Whether an adapter is a CPU one (a software rasteriser such as lavapipe), whose "device" is
/// the host's cores: the one rule every kernel's layout choice follows ([`ByAdapter`]).
pub fn is_cpu_adapter(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
}

/// Mesa's llvmpipe (lavapipe) stops every loop of a shader invocation once all its loops
/// together have run this many iterations (gallivm's `LP_MAX_TGSI_LOOP_ITERATIONS`), and
/// returns what the invocation has by then, without an error: a pile kernel past it was
/// measured to cost 1024 particles at 0.0013 against the twin's 0.0353.
pub const LLVMPIPE_LOOP_LIMIT: u64 = 65_535;

/// The most loop iterations one shader invocation may run on `info`'s adapter where it caps
/// them ([`LLVMPIPE_LOOP_LIMIT`] on llvmpipe), `None` elsewhere. Kernels whose invocations
/// could run more refuse the work there with a typed error rather than return wrong numbers.
pub fn loop_limit(info: &wgpu::AdapterInfo) -> Option<u64> {
    let llvmpipe = info.name.contains("llvmpipe") || info.driver.contains("llvmpipe");
    llvmpipe.then_some(LLVMPIPE_LOOP_LIMIT)
}

/// A kernel's layout (or driver) chosen by adapter type: what a hardware GPU runs fastest, and
/// what a CPU adapter does, where barriers, many dispatches or emulated 64-bit arithmetic run as
/// host code. `GpuOptions` forces either; the parity tests run both.
pub trait ByAdapter: Sized {
    /// The choice for hardware GPUs.
    const HARDWARE: Self;
    /// The choice for CPU adapters ([`is_cpu_adapter`]).
    const CPU_ADAPTER: Self;
    /// The faster choice for `info`.
    fn for_adapter(info: &wgpu::AdapterInfo) -> Self {
        if is_cpu_adapter(info) {
            Self::CPU_ADAPTER
        } else {
            Self::HARDWARE
        }
    }
}
