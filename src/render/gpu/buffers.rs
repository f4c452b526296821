//! GPU buffers that persist between calls and grow on demand, and reading buffers back.
//!
//! The steady state of a renderer allocates nothing: a [`GrowableBuffer`] is reallocated only when
//! a call needs more than it holds, geometrically so that a slowly growing map costs O(log n)
//! reallocations, and never beyond the adapter's storage-binding limit (a kernel could not bind a
//! larger buffer whole): asking for more fails with [`Error::BudgetExceeded`] naming the buffer.

use std::sync::mpsc;

use super::GpuContext;
use crate::{Error, Result};

/// Smallest capacity, in bytes: a zero-sized binding is invalid, and tiny buffers only churn.
pub const MIN_CAPACITY: u64 = 256;

/// The capacity to reallocate to when `required` bytes are needed and `current` are held, for a
/// buffer that may not exceed `limit` bytes; `None` when `current` already suffices.
///
/// Policy: at least double (amortised O(1) per byte appended), at least `required`, at least
/// [`MIN_CAPACITY`], rounded up to 256 bytes, clamped to `limit` (rounded down to 4 bytes, wgpu's
/// copy alignment). `required > limit` is an error.
pub fn grown_capacity(current: u64, required: u64, limit: u64, what: &str) -> Result<Option<u64>> {
    if required <= current {
        return Ok(None);
    }
    let limit = limit & !3;
    if required > limit {
        return Err(Error::BudgetExceeded {
            what: format!("GPU buffer '{what}' (adapter max_storage_buffer_binding_size)"),
            requested: required,
            limit,
        });
    }
    let target = required
        .max(current.saturating_mul(2))
        .max(MIN_CAPACITY)
        .saturating_add(255)
        & !255;
    Ok(Some(target.min(limit)))
}

/// A storage (or staging) buffer that keeps its allocation between calls and grows when needed.
///
/// Anything that binds the buffer must rebind after a reallocation: [`GrowableBuffer::reserve`]
/// says when one happened, and [`GrowableBuffer::generation`] counts them.
#[derive(Debug)]
pub struct GrowableBuffer {
    buffer: wgpu::Buffer,
    label: String,
    usage: wgpu::BufferUsages,
    limit: u64,
    generation: u64,
}

impl GrowableBuffer {
    /// A buffer of at least `initial_bytes` with `usage`; `COPY_DST` is always added (and
    /// `COPY_SRC` unless the buffer is mappable) so contents can be uploaded and preserved.
    pub fn new(
        ctx: &GpuContext,
        label: &str,
        usage: wgpu::BufferUsages,
        initial_bytes: u64,
    ) -> Result<Self> {
        let mappable =
            usage.intersects(wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::MAP_WRITE);
        let usage = if mappable {
            usage | wgpu::BufferUsages::COPY_DST
        } else {
            usage | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC
        };
        let caps = ctx.capabilities();
        let limit = if usage.contains(wgpu::BufferUsages::STORAGE) {
            caps.storage_buffer_limit()
        } else {
            caps.max_buffer_size & !3
        };
        let capacity = grown_capacity(0, initial_bytes.max(MIN_CAPACITY), limit, label)?
            .unwrap_or(MIN_CAPACITY);
        let buffer = create(ctx, label, usage, capacity)?;
        Ok(GrowableBuffer {
            buffer,
            label: label.to_string(),
            usage,
            limit,
            generation: 0,
        })
    }

    /// The current wgpu buffer (valid until the next reallocation).
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    /// Capacity in bytes.
    pub fn capacity(&self) -> u64 {
        self.buffer.size()
    }

    /// The most bytes this buffer may ever hold.
    pub fn limit(&self) -> u64 {
        self.limit
    }

    /// How many times the buffer was reallocated.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Makes room for `bytes`, discarding the contents if it reallocates; returns whether it did.
    pub fn reserve(&mut self, ctx: &GpuContext, bytes: u64) -> Result<bool> {
        let Some(capacity) = grown_capacity(self.capacity(), bytes, self.limit, &self.label)?
        else {
            return Ok(false);
        };
        self.buffer = create(ctx, &self.label, self.usage, capacity)?;
        self.generation += 1;
        tracing::debug!(buffer = %self.label, capacity, "GPU buffer grown");
        Ok(true)
    }

    /// Makes room for `bytes`, keeping the first `keep_bytes` (a multiple of 4) of the contents.
    pub fn reserve_preserving(
        &mut self,
        ctx: &GpuContext,
        bytes: u64,
        keep_bytes: u64,
    ) -> Result<bool> {
        if !keep_bytes.is_multiple_of(4) || keep_bytes > self.capacity() {
            return Err(Error::invalid(
                format!("bytes to keep of GPU buffer '{}'", self.label),
                format!(
                    "{keep_bytes} is not a multiple of 4 within the capacity {}",
                    self.capacity()
                ),
            ));
        }
        if !self.usage.contains(wgpu::BufferUsages::COPY_SRC) {
            return Err(Error::Unsupported(format!(
                "preserving the contents of mappable GPU buffer '{}'",
                self.label
            )));
        }
        let Some(capacity) = grown_capacity(self.capacity(), bytes, self.limit, &self.label)?
        else {
            return Ok(false);
        };
        let grown = create(ctx, &self.label, self.usage, capacity)?;
        ctx.scoped(&format!("preserving GPU buffer '{}'", self.label), || {
            let mut encoder =
                ctx.device()
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("grow"),
                    });
            if keep_bytes > 0 {
                encoder.copy_buffer_to_buffer(&self.buffer, 0, &grown, 0, keep_bytes);
            }
            ctx.queue().submit([encoder.finish()]);
            Ok(())
        })?;
        self.buffer = grown;
        self.generation += 1;
        tracing::debug!(buffer = %self.label, capacity, keep_bytes, "GPU buffer grown");
        Ok(true)
    }

    /// Uploads `data` at the start of the buffer (growing it if needed, discarding the rest).
    /// The write happens before the next submission's commands.
    pub fn write<T: bytemuck::NoUninit>(&mut self, ctx: &GpuContext, data: &[T]) -> Result<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if !bytes.len().is_multiple_of(4) {
            return Err(Error::invalid(
                format!("upload to GPU buffer '{}'", self.label),
                format!("{} bytes is not a multiple of 4", bytes.len()),
            ));
        }
        self.reserve(ctx, bytes.len() as u64)?;
        if !bytes.is_empty() {
            ctx.queue().write_buffer(&self.buffer, 0, bytes);
        }
        Ok(())
    }
}

fn create(
    ctx: &GpuContext,
    label: &str,
    usage: wgpu::BufferUsages,
    size: u64,
) -> Result<wgpu::Buffer> {
    ctx.scoped(
        &format!("allocating {size} bytes for GPU buffer '{label}'"),
        || {
            Ok(ctx.device().create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage,
                mapped_at_creation: false,
            }))
        },
    )
}

/// Reads GPU buffers back through a staging buffer that it keeps between calls.
#[derive(Debug)]
pub struct Readback {
    staging: GrowableBuffer,
}

impl Readback {
    /// A reader with a small staging buffer (it grows to the largest read).
    pub fn new(ctx: &GpuContext) -> Result<Self> {
        Ok(Readback {
            staging: GrowableBuffer::new(
                ctx,
                "readback staging",
                wgpu::BufferUsages::MAP_READ,
                MIN_CAPACITY,
            )?,
        })
    }

    /// Fills `out` from `source`, starting `byte_offset` bytes in; blocks until the GPU has run
    /// everything submitted before. `byte_offset` and `out`'s byte size must be multiples of 4.
    pub fn read_into<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
        &mut self,
        ctx: &GpuContext,
        source: &wgpu::Buffer,
        byte_offset: u64,
        out: &mut [T],
    ) -> Result<()> {
        let bytes = std::mem::size_of_val(out) as u64;
        if bytes == 0 {
            return Ok(());
        }
        if !byte_offset.is_multiple_of(4) || !bytes.is_multiple_of(4) {
            return Err(Error::invalid(
                "GPU readback range",
                format!("offset {byte_offset} and size {bytes} must be multiples of 4"),
            ));
        }
        let end = byte_offset.checked_add(bytes);
        if end.is_none_or(|end| end > source.size()) {
            return Err(Error::size_mismatch(
                "GPU readback source",
                format!(">= {byte_offset} + {bytes} bytes"),
                source.size(),
            ));
        }
        self.staging.reserve(ctx, bytes)?;
        let staging = self.staging.buffer();
        ctx.scoped("GPU readback", || {
            let mut encoder =
                ctx.device()
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("readback"),
                    });
            encoder.copy_buffer_to_buffer(source, byte_offset, staging, 0, bytes);
            let submission = ctx.queue().submit([encoder.finish()]);
            let (sender, receiver) = mpsc::channel();
            staging.map_async(wgpu::MapMode::Read, 0..bytes, move |r| {
                // The receiver outlives the wait below; a send error cannot happen.
                let _ = sender.send(r);
            });
            ctx.wait(Some(submission))?;
            match receiver.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(Error::Gpu(format!("mapping readback buffer: {e}"))),
                Err(_) => return Err(Error::Gpu("readback mapping never completed".into())),
            }
            let copied = staging
                .get_mapped_range(0..bytes)
                .map(|view| {
                    bytemuck::cast_slice_mut::<T, u8>(out).copy_from_slice(&view);
                })
                .map_err(|e| Error::Gpu(format!("reading mapped readback buffer: {e}")));
            staging.unmap();
            copied
        })
    }

    /// Reads `count` values of `T` from `source` starting at `byte_offset`.
    pub fn read<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
        &mut self,
        ctx: &GpuContext,
        source: &wgpu::Buffer,
        byte_offset: u64,
        count: usize,
    ) -> Result<Vec<T>> {
        let mut out = vec![T::zeroed(); count];
        self.read_into(ctx, source, byte_offset, &mut out)?;
        Ok(out)
    }
}

/// One-off read of `count` values of `T` from the start of `source` (allocates a staging buffer;
/// use a [`Readback`] in loops).
pub fn read_buffer<T: bytemuck::AnyBitPattern + bytemuck::NoUninit>(
    ctx: &GpuContext,
    source: &wgpu::Buffer,
    count: usize,
) -> Result<Vec<T>> {
    Readback::new(ctx)?.read(ctx, source, 0, count)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIB: u64 = 1 << 20;

    #[test]
    fn no_growth_when_the_capacity_suffices() {
        assert_eq!(grown_capacity(1024, 1024, 128 * MIB, "b").ok(), Some(None));
        assert_eq!(grown_capacity(1024, 0, 128 * MIB, "b").ok(), Some(None));
    }

    #[test]
    fn growth_at_least_doubles_and_rounds_to_256() {
        assert_eq!(
            grown_capacity(1024, 1025, 128 * MIB, "b").ok(),
            Some(Some(2048))
        );
        // Far beyond double: exactly what is needed, rounded up.
        assert_eq!(
            grown_capacity(1024, 1_000_001, 128 * MIB, "b").ok(),
            Some(Some(1_000_192))
        );
        assert_eq!(
            grown_capacity(0, 1, 128 * MIB, "b").ok(),
            Some(Some(MIN_CAPACITY))
        );
    }

    #[test]
    fn growth_is_logarithmic_in_the_final_size() {
        let (mut capacity, mut reallocations) = (0u64, 0);
        for required in (0..=100 * MIB).step_by(4096) {
            if let Ok(Some(c)) = grown_capacity(capacity, required, 128 * MIB, "b") {
                assert!(c >= required && c % 4 == 0);
                capacity = c;
                reallocations += 1;
            }
        }
        assert!(reallocations <= 20, "{reallocations} reallocations");
    }

    #[test]
    fn growth_clamps_to_the_limit_and_fails_beyond_it() {
        let limit = 128 * MIB;
        assert_eq!(
            grown_capacity(100 * MIB, 100 * MIB + 1, limit, "b").ok(),
            Some(Some(limit))
        );
        // A limit that is not word-aligned is rounded down.
        assert_eq!(grown_capacity(0, 1000, 1003, "b").ok(), Some(Some(1000)));
        match grown_capacity(0, limit + 1, limit, "sort keys") {
            Err(Error::BudgetExceeded {
                what,
                requested,
                limit: l,
            }) => {
                assert!(what.contains("sort keys") && what.contains("max_storage_buffer"));
                assert_eq!((requested, l), (limit + 1, limit));
            }
            other => panic!("expected BudgetExceeded, got {other:?}"),
        }
    }
}
