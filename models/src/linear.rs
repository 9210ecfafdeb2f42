//! `Linear(x) = x·Wᵀ + b` with W given `[out, in]` as in PyTorch, into a preallocated output,
//! loaded from a weight source at the source's precision.
//!
//! [`Linear`] keeps W as a [`Weight`]: packed once at load for the kernel of its precision.

use checkpoint::{Init, WeightError, WeightSource};
use kernels::mix::MixWeights;
use kernels::product::{matmul_shared, Product, Weight};
use kernels::Par;
use kv_format::dtype::KvBuffer;
pub use model_config::Precision;

/// Tensor `name` of `shape` as a layer of `precision` holds it: as bf16 it comes as bf16 bits (a
/// BF16 file's as they are), so no f32 copy of it is ever made; as f32 (and for int8, which
/// quantizes it next) its f32 values, one tensor at a time.
enum AtPrecision {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
}

fn tensor_at_precision(
    w: &mut dyn WeightSource,
    name: &str,
    shape: &[usize],
    init: Init,
    precision: Precision,
) -> Result<AtPrecision, WeightError> {
    Ok(match precision {
        Precision::F32 | Precision::Int8 => AtPrecision::F32(w.tensor(name, shape, init)?),
        Precision::Bf16 => AtPrecision::Bf16(w.tensor_bf16(name, shape, init)?),
    })
}

/// Loads W: tensor `name` of `shape` (its elements `[out_dim, in_dim]` row-major, e.g. a
/// convolution's `[out, in, kt, kh, kw]`) at the source's precision.
pub fn load_weight(
    w: &mut dyn WeightSource,
    name: &str,
    shape: &[usize],
    (out_dim, in_dim): (usize, usize),
    init: Init,
) -> Result<Weight, WeightError> {
    debug_assert_eq!(shape.iter().product::<usize>(), out_dim * in_dim);
    let precision = w.precision();
    // At int8, a file's Q8_0 blocks (a GGUF tensor's) as they are, where they run along in_dim.
    if let Some((scales, qs)) = w.tensor_q8_0(name, shape)? {
        if let Some(packed) = kernels::int8::PackedQ8::from_blocks(&scales, &qs, out_dim, in_dim) {
            return Ok(Weight::Q8(packed));
        }
    }
    Ok(
        match tensor_at_precision(w, name, shape, init, precision)? {
            AtPrecision::F32(v) => Weight::pack(&v, out_dim, in_dim, precision),
            AtPrecision::Bf16(bits) => Weight::from_bf16_bits(&bits, out_dim, in_dim),
        },
    )
}

/// A memory-mapped tensor's bits as the in-place bf16 products read them.
#[derive(Debug)]
struct MappedBits(checkpoint::MappedBf16);

impl kernels::bf16::Bf16Bits for MappedBits {
    fn bits(&self) -> &[u16] {
        self.0.bits()
    }
}

/// [`load_weight`] of W `[out_dim, in_dim]`, read in place from the file's memory map where the
/// source gives it so (a BF16 tensor at bf16 precision: [`Weight::Bf16InPlace`]), so that the
/// weight is shared page cache, not private memory; packed as [`load_weight`] does otherwise.
/// For the text encoder, whose 11 GB must not be private beside the hub.
pub fn load_weight_in_place(
    w: &mut dyn WeightSource,
    name: &str,
    (out_dim, in_dim): (usize, usize),
    init: Init,
) -> Result<Weight, WeightError> {
    if let Some(mapped) = w.tensor_bf16_in_place(name, &[out_dim, in_dim])? {
        let bits = std::sync::Arc::new(MappedBits(mapped));
        if let Some(rows) = kernels::bf16::Bf16Rows::new(bits, out_dim, in_dim) {
            return Ok(Weight::Bf16InPlace(rows));
        }
    }
    load_weight(w, name, &[out_dim, in_dim], (out_dim, in_dim), init)
}

/// A lookup table (an embedding) as [`load_table`] gives it, or read in place from the file's
/// memory map ([`load_table_in_place`]).
pub enum Table {
    Loaded(KvBuffer),
    InPlace(checkpoint::MappedBf16),
}

impl Table {
    pub fn values(&self) -> kv_format::dtype::KvValues<'_> {
        match self {
            Table::Loaded(b) => b.values(),
            Table::InPlace(m) => kv_format::dtype::KvValues::Bf16(m.bits()),
        }
    }

    /// Bytes of private memory it holds (none in place).
    pub fn private_bytes(&self) -> usize {
        match self {
            Table::Loaded(b) => b.values().bytes(),
            Table::InPlace(_) => 0,
        }
    }
}

/// [`load_table`], read in place where the source gives it so (a BF16 table at bf16): a lookup
/// then touches only the looked-up rows' pages (UMT5's 2.1 GB vocabulary, 20 rows a prompt).
pub fn load_table_in_place(
    w: &mut dyn WeightSource,
    name: &str,
    (rows, width): (usize, usize),
    init: Init,
) -> Result<Table, WeightError> {
    if let Some(mapped) = w.tensor_bf16_in_place(name, &[rows, width])? {
        return Ok(Table::InPlace(mapped));
    }
    Ok(Table::Loaded(load_table(w, name, (rows, width), init)?))
}

/// Loads W `[blocks·block_rows, in_dim]` as one weight per block of `block_rows` rows (a
/// projection split by attention head), at the source's precision.
pub fn load_weight_blocks(
    w: &mut dyn WeightSource,
    name: &str,
    (out_dim, in_dim): (usize, usize),
    block_rows: usize,
    init: Init,
) -> Result<Vec<Weight>, WeightError> {
    debug_assert_eq!(out_dim % block_rows, 0);
    let precision = w.precision();
    Ok(
        match tensor_at_precision(w, name, &[out_dim, in_dim], init, precision)? {
            AtPrecision::F32(v) => Weight::pack_blocks(&v, block_rows, in_dim, precision),
            AtPrecision::Bf16(bits) => Weight::blocks_from_bf16_bits(&bits, block_rows, in_dim),
        },
    )
}

/// Loads mix coefficients `A [rows, layers]` (tensor `name` of `shape`) at the source's
/// precision (bf16 at int8: the mix is no product).
pub fn load_mix(
    w: &mut dyn WeightSource,
    name: &str,
    shape: &[usize],
    (rows, layers): (usize, usize),
    init: Init,
) -> Result<MixWeights, WeightError> {
    let precision = w.precision().besides_products();
    Ok(
        match tensor_at_precision(w, name, shape, init, precision)? {
            AtPrecision::F32(v) => MixWeights::f32(v, rows, layers),
            AtPrecision::Bf16(bits) => MixWeights::bf16(&bits, rows, layers),
        },
    )
}

/// Loads a lookup table `[rows, width]` (an embedding) at the source's precision: as bf16 the
/// tensor's bits (half the bytes; rows are widened as they are looked up), as f32 its values;
/// at int8 as at bf16.
pub fn load_table(
    w: &mut dyn WeightSource,
    name: &str,
    (rows, width): (usize, usize),
    init: Init,
) -> Result<KvBuffer, WeightError> {
    let precision = w.precision().besides_products();
    Ok(
        match tensor_at_precision(w, name, &[rows, width], init, precision)? {
            AtPrecision::F32(v) => KvBuffer::F32(v),
            AtPrecision::Bf16(bits) => KvBuffer::Bf16(bits),
        },
    )
}

/// A dense layer.
#[derive(Debug, Clone)]
pub struct Linear {
    /// W `[out_dim, in_dim]`, packed for the product (it carries both dimensions).
    pub weight: Weight,
    pub bias: Option<Vec<f32>>,
}

impl Linear {
    /// An f32 layer from W `[out_dim, in_dim]` row-major and an optional bias `[out_dim]`.
    pub fn new(weight: &[f32], bias: Option<Vec<f32>>, in_dim: usize, out_dim: usize) -> Self {
        Self::with_precision(weight, bias, in_dim, out_dim, Precision::F32)
    }

    /// [`Linear::new`] at `precision`.
    pub fn with_precision(
        weight: &[f32],
        bias: Option<Vec<f32>>,
        in_dim: usize,
        out_dim: usize,
        precision: Precision,
    ) -> Self {
        assert!(bias.as_ref().is_none_or(|b| b.len() == out_dim));
        Self {
            weight: Weight::pack(weight, out_dim, in_dim, precision),
            bias,
        }
    }

    pub fn in_dim(&self) -> usize {
        self.weight.in_dim()
    }

    pub fn out_dim(&self) -> usize {
        self.weight.out_dim()
    }

    /// Loads `<prefix>.weight [out, in]` (at the source's precision) and (with `bias`)
    /// `<prefix>.bias [out]` (f32); seeded init is PyTorch's default (uniform ±1/sqrt(in) for
    /// both).
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Self, WeightError> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let weight = load_weight(
            w,
            &format!("{prefix}.weight"),
            &[out_dim, in_dim],
            (out_dim, in_dim),
            Init::Uniform(bound),
        )?;
        let bias = if bias {
            Some(w.tensor(&format!("{prefix}.bias"), &[out_dim], Init::Uniform(bound))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// [`Linear::load`] without a bias, W read in place where the source gives it so
    /// ([`load_weight_in_place`]).
    pub fn load_in_place(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
    ) -> Result<Self, WeightError> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let name = format!("{prefix}.weight");
        let weight = load_weight_in_place(w, &name, (out_dim, in_dim), Init::Uniform(bound))?;
        Ok(Self { weight, bias: None })
    }

    /// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ + b`, no allocation.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32], par: Par) {
        let (k, n) = (self.in_dim(), self.out_dim());
        self.weight
            .matmul_rows(x, k, rows, self.bias.as_deref(), out, n, par);
    }

    /// FLOPs of one forward over `rows` rows (multiply-adds count 2).
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * rows as f64 * self.in_dim() as f64 * self.out_dim() as f64
    }
}

/// `out_i = x · W_iᵀ + b_i` for several layers of one input (the q, k, v projections), x packed
/// once for all of them where their precision allows it ([`matmul_shared`]). Allocates nothing.
pub fn forward_shared<const N: usize>(
    x: &[f32],
    rows: usize,
    layers: [(&Linear, &mut [f32]); N],
    par: Par,
) {
    matmul_shared(
        x,
        rows,
        layers.map(|(l, out)| Product {
            weight: &l.weight,
            bias: l.bias.as_deref(),
            out,
        }),
        par,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_plain_loops() {
        for (rows, i, o) in [(5, 7, 3), (40, 9, 70), (1, 4, 33)] {
            check(rows, i, o);
        }
    }

    fn check(rows: usize, i: usize, o: usize) {
        let weight: Vec<f32> = (0..o * i).map(|v| (v as f32 * 0.37).sin()).collect();
        let bias: Vec<f32> = (0..o).map(|c| c as f32 * 0.25 - 1.0).collect();
        let l = Linear::new(&weight, Some(bias.clone()), i, o);
        let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; rows * o];
        l.forward(&x, rows, &mut out, Par::Seq);
        for r in 0..rows {
            for c in 0..o {
                let want: f64 = (0..i)
                    .map(|k| f64::from(x[r * i + k]) * f64::from(weight[c * i + k]))
                    .sum::<f64>()
                    + f64::from(bias[c]);
                assert!((f64::from(out[r * o + c]) - want).abs() < 1e-5);
            }
        }
    }
}
