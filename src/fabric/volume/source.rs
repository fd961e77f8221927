//! Label volumes read slice by slice: multi-page TIFF (one page per z-slice, as tifffile and SPAM
//! write them), HDF5 datasets (hyperslabs of whole z-slices) and volumes held in memory.
//!
//! A reader hands out z-slices in order, each a row-major `ny × nx` array of labels (x fastest),
//! and can be rewound for a second pass. Labels are kept in the narrowest unsigned type that holds
//! them ([`Label`]: u8, u16 or u32) so that a 16-bit volume costs 2 bytes a voxel in memory.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::tags::Tag;

use crate::error::{InputError, InputErrorKind};
use hdf5_metno as hdf5;

/// An unsigned integer label type: u8, u16 or u32.
pub trait Label: Copy + Eq + Ord + Default + Send + Sync + std::fmt::Debug + bytemuck::Pod + 'static {
    /// The label as u32.
    fn get(self) -> u32;
    /// `v` in this type, if it fits.
    fn from_u32(v: u32) -> Option<Self>;
    /// Converts a decoded TIFF page into labels of this type, or says why it cannot.
    fn from_tiff(r: DecodingResult) -> Result<Vec<Self>, String>;
}

fn not_integer(kind: &str) -> String {
    format!("the pixels are {kind}, not integer labels: give the labelled (segmented) image, not the reconstruction")
}

fn check_nonneg<S: Copy + Into<i64>, T: TryFrom<i64>>(v: Vec<S>) -> Result<Vec<T>, String> {
    v.into_iter()
        .map(|x| {
            let x: i64 = x.into();
            T::try_from(x).map_err(|_| format!("label {x} is negative or too large: labels must be ≥ 0 (0 = pore)"))
        })
        .collect()
}

fn describe(r: &DecodingResult) -> &'static str {
    match r {
        DecodingResult::U8(_) => "8-bit unsigned",
        DecodingResult::U16(_) => "16-bit unsigned",
        DecodingResult::U32(_) => "32-bit unsigned",
        DecodingResult::U64(_) => "64-bit unsigned",
        DecodingResult::I8(_) => "8-bit signed",
        DecodingResult::I16(_) => "16-bit signed",
        DecodingResult::I32(_) => "32-bit signed",
        DecodingResult::I64(_) => "64-bit signed",
        DecodingResult::F16(_) => "16-bit floating point",
        DecodingResult::F32(_) => "32-bit floating point",
        DecodingResult::F64(_) => "64-bit floating point",
    }
}

fn float_check(r: &DecodingResult) -> Result<(), String> {
    match r {
        DecodingResult::F16(_) | DecodingResult::F32(_) | DecodingResult::F64(_) => Err(not_integer(describe(r))),
        _ => Ok(()),
    }
}

impl Label for u8 {
    fn get(self) -> u32 {
        self as u32
    }
    fn from_u32(v: u32) -> Option<u8> {
        u8::try_from(v).ok()
    }
    fn from_tiff(r: DecodingResult) -> Result<Vec<u8>, String> {
        float_check(&r)?;
        match r {
            DecodingResult::U8(v) => Ok(v),
            DecodingResult::I8(v) => check_nonneg(v),
            o => Err(format!("page is {} where the first page is 8-bit", describe(&o))),
        }
    }
}

impl Label for u16 {
    fn get(self) -> u32 {
        self as u32
    }
    fn from_u32(v: u32) -> Option<u16> {
        u16::try_from(v).ok()
    }
    fn from_tiff(r: DecodingResult) -> Result<Vec<u16>, String> {
        float_check(&r)?;
        match r {
            DecodingResult::U16(v) => Ok(v),
            DecodingResult::I16(v) => check_nonneg(v),
            o => Err(format!("page is {} where the first page is 16-bit", describe(&o))),
        }
    }
}

impl Label for u32 {
    fn get(self) -> u32 {
        self
    }
    fn from_u32(v: u32) -> Option<u32> {
        Some(v)
    }
    fn from_tiff(r: DecodingResult) -> Result<Vec<u32>, String> {
        float_check(&r)?;
        match r {
            DecodingResult::U32(v) => Ok(v),
            DecodingResult::I32(v) => check_nonneg(v),
            DecodingResult::U64(v) => v
                .into_iter()
                .map(|x| u32::try_from(x).map_err(|_| format!("label {x} does not fit in 32 bits")))
                .collect(),
            DecodingResult::I64(v) => check_nonneg(v),
            o => Err(format!("page is {} where the first page is 32/64-bit", describe(&o))),
        }
    }
}

/// The storage type of a label volume, chosen from the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelType {
    /// 8-bit labels.
    U8,
    /// 16-bit labels.
    U16,
    /// 32-bit labels (also used for signed and 64-bit files, checked value by value).
    U32,
}

/// A source of z-slices, in order from z = 0.
pub trait SliceReader<T: Label>: Send {
    /// `[nz, ny, nx]`.
    fn shape(&self) -> [usize; 3];
    /// The file (for messages).
    fn file(&self) -> &Path;
    /// The next slice (`ny·nx` labels, x fastest), or `None` after the last.
    fn next_slice(&mut self) -> Result<Option<Vec<T>>, InputError>;
    /// Starts again from z = 0.
    fn rewind(&mut self) -> Result<(), InputError>;
}

/// The kind of file, from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// TIFF or BigTIFF.
    Tiff,
    /// HDF5.
    Hdf5,
}

/// Recognises TIFF (`II*\0`, `MM\0*`, BigTIFF `II+\0`, `MM\0+`) and HDF5 (`\x89HDF\r\n\x1a\n`)
/// files by their signature.
pub fn sniff(path: &Path) -> Result<FileKind, InputError> {
    let mut f = File::open(path).map_err(|e| InputError::io(path, &e))?;
    let mut head = [0u8; 8];
    let n = read_up_to(&mut f, &mut head).map_err(|e| InputError::io(path, &e))?;
    let h = &head[..n];
    if h.starts_with(b"II*\0") || h.starts_with(b"MM\0*") || h.starts_with(b"II+\0") || h.starts_with(b"MM\0+") {
        return Ok(FileKind::Tiff);
    }
    if h.starts_with(b"\x89HDF\r\n\x1a\n") {
        return Ok(FileKind::Hdf5);
    }
    Err(InputError::new(
        InputErrorKind::Format,
        path,
        format!(
            "not a TIFF or HDF5 file ({}): give a labelled volume as a multi-page TIFF or an HDF5 dataset",
            if n == 0 { "the file is empty".to_string() } else { format!("it starts with bytes {:02x?}", h) }
        ),
    ))
}

fn read_up_to(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

// ---------------------------------------------------------------------------------------------
// TIFF

/// A multi-page TIFF read page by page: page `k` is the z-slice `k`.
pub struct TiffReader<T: Label> {
    path: PathBuf,
    shape: [usize; 3],
    decoder: Option<Decoder<BufReader<File>>>,
    next: usize,
    _t: std::marker::PhantomData<T>,
}

fn tiff_err(path: &Path, page: Option<usize>, nz: usize, e: impl std::fmt::Display) -> InputError {
    let at = match page {
        Some(p) => format!("page {} of {}: ", p + 1, nz),
        None => String::new(),
    };
    let e = e.to_string();
    let hint = if e.contains("end of file") || e.contains("UnexpectedEof") || e.contains("failed to fill whole buffer") {
        " (the file looks truncated: was it copied completely?)"
    } else if e.to_lowercase().contains("limit") {
        " (a size in the file is larger than the file itself, or a page is over 4 GiB: the file is damaged)"
    } else {
        ""
    };
    InputError::new(InputErrorKind::Format, path, format!("{at}cannot decode the TIFF: {e}{hint}"))
}

/// The largest decoded TIFF page (one z-slice) accepted, bytes.
pub const MAX_TIFF_PAGE_BYTES: usize = 4 << 30;

fn open_decoder(path: &Path) -> Result<Decoder<BufReader<File>>, InputError> {
    let f = File::open(path).map_err(|e| InputError::io(path, &e))?;
    // A small buffer: page data (larger) is then read straight into the decoder's buffer, one
    // copy fewer; only the directories go through this one.
    // Limits that a damaged file cannot talk past: a directory value or a compressed segment
    // is stored in the file, so it is no larger than the file; a decoded page (a z-slice) of
    // more than 4 GiB is no label image. Unlimited, a flipped byte in a tag's count asked for
    // 88 GB and aborted the process.
    let len = f.metadata().map(|m| m.len()).unwrap_or(u64::MAX);
    let in_file = usize::try_from(len).unwrap_or(usize::MAX).max(1 << 20);
    let mut limits = Limits::unlimited();
    limits.ifd_value_size = in_file;
    limits.intermediate_buffer_size = in_file;
    limits.decoding_buffer_size = MAX_TIFF_PAGE_BYTES;
    Decoder::new(BufReader::with_capacity(64 << 10, f))
        .map(|d| d.with_limits(limits))
        .map_err(|e| tiff_err(path, None, 0, e))
}

/// Opens a TIFF, counts its pages and checks that every page has the first page's size; returns
/// the shape `[nz, ny, nx]` and the label type.
pub fn probe_tiff(path: &Path) -> Result<([usize; 3], LabelType), InputError> {
    let mut d = open_decoder(path)?;
    let (w, h) = d.dimensions().map_err(|e| tiff_err(path, Some(0), 1, e))?;
    let ct = d.colortype().map_err(|e| tiff_err(path, Some(0), 1, e))?;
    let ty = match ct {
        tiff::ColorType::Gray(8) => LabelType::U8,
        tiff::ColorType::Gray(16) => LabelType::U16,
        tiff::ColorType::Gray(32) | tiff::ColorType::Gray(64) => LabelType::U32,
        other => {
            return Err(InputError::new(
                InputErrorKind::Format,
                path,
                format!("pixels are {other:?}: a label image has one integer sample (8, 16 or 32 bits) per pixel"),
            ))
        }
    };
    let fmt = d.find_tag_unsigned_vec::<u16>(Tag::SampleFormat).map_err(|e| tiff_err(path, Some(0), 1, e))?.unwrap_or_default();
    if fmt.first() == Some(&3) {
        return Err(InputError::new(InputErrorKind::Format, path, not_integer("floating point")));
    }
    let mut nz = 1;
    while d.more_images() {
        d.next_image().map_err(|e| tiff_err(path, Some(nz), nz + 1, e))?;
        let dims = d.dimensions().map_err(|e| tiff_err(path, Some(nz), nz + 1, e))?;
        if dims != (w, h) {
            return Err(InputError::new(
                InputErrorKind::Format,
                path,
                format!("page {} is {}×{} pixels where page 1 is {w}×{h}: every z-slice must have the same size", nz + 1, dims.0, dims.1),
            ));
        }
        nz += 1;
    }
    Ok(([nz, h as usize, w as usize], ty))
}

impl<T: Label> TiffReader<T> {
    /// Opens `path` whose shape was found by [`probe_tiff`].
    pub fn open(path: &Path, shape: [usize; 3]) -> Result<Self, InputError> {
        Ok(TiffReader { path: path.to_path_buf(), shape, decoder: Some(open_decoder(path)?), next: 0, _t: Default::default() })
    }
}

impl<T: Label> SliceReader<T> for TiffReader<T> {
    fn shape(&self) -> [usize; 3] {
        self.shape
    }
    fn file(&self) -> &Path {
        &self.path
    }
    fn next_slice(&mut self) -> Result<Option<Vec<T>>, InputError> {
        let nz = self.shape[0];
        if self.next >= nz {
            return Ok(None);
        }
        let k = self.next;
        let d = self.decoder.as_mut().expect("decoder present");
        if k > 0 {
            d.next_image().map_err(|e| tiff_err(&self.path, Some(k), nz, e))?;
        }
        let img = d.read_image().map_err(|e| tiff_err(&self.path, Some(k), nz, e))?;
        let v = T::from_tiff(img).map_err(|m| InputError::new(InputErrorKind::Format, &self.path, format!("page {} of {nz}: {m}", k + 1)))?;
        if v.len() != self.shape[1] * self.shape[2] {
            return Err(InputError::new(
                InputErrorKind::Format,
                &self.path,
                format!("page {} of {nz}: {} samples for {}×{} pixels (one sample per pixel expected)", k + 1, v.len(), self.shape[2], self.shape[1]),
            ));
        }
        self.next += 1;
        Ok(Some(v))
    }
    fn rewind(&mut self) -> Result<(), InputError> {
        self.decoder = Some(open_decoder(&self.path)?);
        self.next = 0;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// HDF5

/// An HDF5 dataset of rank 3, `(z, y, x)`, read in hyperslabs of whole z-slices (a chunk's depth
/// at a time, so that compressed chunks are decompressed once).
pub struct H5Reader<T: Label> {
    path: PathBuf,
    name: String,
    ds: hdf5::Dataset,
    shape: [usize; 3],
    stored: hdf5::types::TypeDescriptor,
    slab: usize,
    next: usize,
    buffered: std::collections::VecDeque<Vec<T>>,
}

fn h5_err(path: &Path, name: &str, e: impl std::fmt::Display) -> InputError {
    InputError::new(InputErrorKind::Format, path, format!("HDF5 error: {e}")).in_column(name)
}

/// The registered name of an HDF5 filter id (the common ones; see the HDF Group's registry).
fn filter_name(id: hdf5::filters::H5Z_filter_t) -> Option<&'static str> {
    Some(match id {
        1 => "gzip (deflate)",
        2 => "shuffle",
        3 => "fletcher32",
        4 => "szip",
        5 => "nbit",
        6 => "scaleoffset",
        307 => "bzip2",
        32000 => "lzf",
        32001 => "blosc",
        32004 => "lz4",
        32008 => "bitshuffle",
        32013 => "zfp",
        32015 => "zstd",
        32026 => "blosc2",
        _ => return None,
    })
}

/// If `ds` is stored through a filter that this process's HDF5 library cannot decode (h5py's
/// built-in `lzf`, or a plugin such as blosc that is not installed), what to say about it. The
/// HDF5 library's own message at the first read is a failure to open its plugin directory,
/// which does not say that the file is fine and a filter is missing. The filter ids come from
/// the dataset creation property list.
pub fn missing_filter(ds: &hdf5::Dataset) -> Option<String> {
    let filters = ds.dcpl().and_then(|p| p.get_filters()).ok()?;
    let missing: Vec<String> = filters
        .iter()
        .map(|f| f.id())
        .filter(|&id| {
            let info = hdf5::filters::Filter::get_info(id);
            !(info.is_available && info.decode_enabled)
        })
        .map(|id| match filter_name(id) {
            Some(n) => format!("{n} (filter id {id})"),
            None => format!("filter id {id}"),
        })
        .collect();
    if missing.is_empty() {
        return None;
    }
    Some(format!(
        "the dataset is compressed with the HDF5 filter {}, which the HDF5 library grainforce uses does not have: re-save it with gzip (h5py: create_dataset(..., compression=\"gzip\")), or install the filter's HDF5 plugin (e.g. from hdf5plugin) and point HDF5_PLUGIN_PATH at it",
        missing.join(" and ")
    ))
}

/// The hidden subcommand whose child reads an HDF5 label volume and streams its slices to this
/// process ([`super::stream`]).
pub const PROBE_LABELS_SUBCOMMAND: &str = "probe-labels";

/// Opens dataset `name` of the HDF5 file `path`; returns it, its shape `[nz, ny, nx]`, stored type
/// and the label type to read it as.
pub fn probe_h5(path: &Path, name: &str) -> Result<(hdf5::Dataset, [usize; 3], hdf5::types::TypeDescriptor, LabelType), InputError> {
    use hdf5::types::{IntSize, TypeDescriptor as TD};
    let file = hdf5::File::open(path).map_err(|e| InputError::new(InputErrorKind::Io, path, format!("cannot open as HDF5: {e}")))?;
    let ds = file.dataset(name).map_err(|_| {
        let names = file.member_names().unwrap_or_default();
        InputError::new(
            InputErrorKind::Reference,
            path,
            format!(
                "no dataset '{name}' in the file (top-level members: {}): give the path of the label dataset with --dataset",
                if names.is_empty() { "none".to_string() } else { names.join(", ") }
            ),
        )
        .in_column(name)
    })?;
    if let Some(msg) = missing_filter(&ds) {
        return Err(InputError::new(InputErrorKind::Format, path, msg).in_column(name));
    }
    let sh = ds.shape();
    if sh.len() != 3 {
        return Err(InputError::new(
            InputErrorKind::Format,
            path,
            format!("dataset has {} dimensions {:?}: a label volume has 3, ordered (z, y, x)", sh.len(), sh),
        )
        .in_column(name));
    }
    // A damaged header can give any shape; a buffer is sized from it, so an absurd one must be
    // an error here, not an allocation failure (an abort) in the reader.
    if sh.iter().any(|&n| n as u64 >= (1 << 31)) || (sh[1] as u64).saturating_mul(sh[2] as u64) > (1 << 32) {
        return Err(InputError::new(
            InputErrorKind::Format,
            path,
            format!("dataset shape (z, y, x) = {sh:?} is not a label volume's (an axis of 2³¹ voxels or more, or a z-slice of more than 2³² voxels): a damaged file? restore it from a copy, or export the labels again"),
        )
        .in_column(name));
    }
    let td = ds.dtype().and_then(|t| t.to_descriptor()).map_err(|e| h5_err(path, name, e))?;
    let ty = match &td {
        TD::Unsigned(IntSize::U1) => LabelType::U8,
        TD::Unsigned(IntSize::U2) => LabelType::U16,
        TD::Unsigned(_) | TD::Integer(_) => LabelType::U32,
        TD::Float(_) => return Err(InputError::new(InputErrorKind::Format, path, not_integer(&format!("{td}"))).in_column(name)),
        other => {
            return Err(InputError::new(InputErrorKind::Format, path, format!("dataset type is {other}: labels must be integers")).in_column(name))
        }
    };
    Ok((ds, [sh[0], sh[1], sh[2]], td, ty))
}

impl<T: Label + hdf5::H5Type> H5Reader<T> {
    /// Wraps a dataset found by [`probe_h5`].
    pub fn new(path: &Path, name: &str, ds: hdf5::Dataset, shape: [usize; 3], stored: hdf5::types::TypeDescriptor) -> Self {
        let chunk_z = ds.chunk().map(|c| c[0]).unwrap_or(1);
        // About 64 MB of labels per read, and whole chunks.
        let per = (64 << 20) / (shape[1] * shape[2] * std::mem::size_of::<T>()).max(1);
        let slab = chunk_z.max(per.max(1) / chunk_z.max(1) * chunk_z.max(1)).max(1);
        H5Reader { path: path.to_path_buf(), name: name.to_string(), ds, shape, stored, slab, next: 0, buffered: Default::default() }
    }
}

impl<T: Label + hdf5::H5Type> SliceReader<T> for H5Reader<T> {
    fn shape(&self) -> [usize; 3] {
        self.shape
    }
    fn file(&self) -> &Path {
        &self.path
    }
    fn next_slice(&mut self) -> Result<Option<Vec<T>>, InputError> {
        use hdf5::types::TypeDescriptor as TD;
        if let Some(s) = self.buffered.pop_front() {
            return Ok(Some(s));
        }
        let nz = self.shape[0];
        if self.next >= nz {
            return Ok(None);
        }
        let k0 = self.next;
        let k1 = (k0 + self.slab).min(nz);
        let n2 = self.shape[1] * self.shape[2];
        let err = |e: hdf5::Error| h5_err(&self.path, &self.name, format!("reading z-slices {k0}..{k1}: {e}"));
        // Unsigned types up to the label type are converted by HDF5 (exact); signed and 64-bit
        // types are read as i64 / u64 and checked, so that a negative label is reported, not wrapped.
        let data: Vec<T> = match self.stored {
            TD::Integer(_) => {
                let a: Vec<i64> = read_slab(&self.ds, k0, k1).map_err(err)?;
                a.into_iter()
                    .map(|x| {
                        if x < 0 || x > u32::MAX as i64 {
                            Err(x)
                        } else {
                            Ok(x)
                        }
                    })
                    .map(|r| r.map(|x| convert::<T>(x as u32)))
                    .collect::<Result<Vec<T>, i64>>()
                    .map_err(|x| InputError::new(InputErrorKind::Value, &self.path, format!("label {x} in z-slices {k0}..{k1}: labels must be 0 ≤ label < 2^32")).in_column(&self.name))?
            }
            TD::Unsigned(hdf5::types::IntSize::U8) => {
                let a: Vec<u64> = read_slab(&self.ds, k0, k1).map_err(err)?;
                a.into_iter()
                    .map(|x| u32::try_from(x).map(convert::<T>).map_err(|_| x))
                    .collect::<Result<Vec<T>, u64>>()
                    .map_err(|x| InputError::new(InputErrorKind::Value, &self.path, format!("label {x} in z-slices {k0}..{k1} does not fit in 32 bits")).in_column(&self.name))?
            }
            _ => read_slab(&self.ds, k0, k1).map_err(err)?,
        };
        for c in data.chunks_exact(n2) {
            self.buffered.push_back(c.to_vec());
        }
        self.next = k1;
        Ok(self.buffered.pop_front())
    }
    fn rewind(&mut self) -> Result<(), InputError> {
        self.next = 0;
        self.buffered.clear();
        Ok(())
    }
}

/// z-slices `k0..k1` (`k0 < k1`) of a rank-3 dataset, in memory (C) order.
fn read_slab<T: hdf5::H5Type>(ds: &hdf5::Dataset, k0: usize, k1: usize) -> hdf5::Result<Vec<T>> {
    // hdf5-metno links its own version of ndarray, whose types this crate cannot name: the
    // never-taken branch ties the array type to `read_dyn`'s return type.
    let a = if k1 <= k0 { ds.read_dyn::<T>()? } else { ds.read_slice((k0..k1, .., ..))? };
    let (v, off) = a.into_raw_vec_and_offset();
    debug_assert!(off.unwrap_or(0) == 0);
    Ok(v)
}

fn convert<T: Label>(x: u32) -> T {
    // Only reached for T = u32 (signed and 64-bit files are read as 32-bit labels).
    let any: &dyn std::any::Any = &x;
    *any.downcast_ref::<T>().expect("signed and 64-bit HDF5 labels are read as u32")
}

// ---------------------------------------------------------------------------------------------
// Memory

/// A label volume held in memory, `(z, y, x)` with x fastest: for generated phantoms and tests.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelVolume<T: Label> {
    /// `[nz, ny, nx]`.
    pub shape: [usize; 3],
    /// `nz·ny·nx` labels, index `(k·ny + j)·nx + i`.
    pub data: Vec<T>,
}

impl<T: Label> LabelVolume<T> {
    /// The label of voxel `(k, j, i)` (z, y, x).
    pub fn at(&self, k: usize, j: usize, i: usize) -> T {
        self.data[(k * self.shape[1] + j) * self.shape[2] + i]
    }
}

/// Reads a [`LabelVolume`] slice by slice.
pub struct MemReader<'a, T: Label> {
    vol: &'a LabelVolume<T>,
    next: usize,
    name: PathBuf,
}

impl<'a, T: Label> MemReader<'a, T> {
    /// A reader over `vol`; `name` is used in messages.
    pub fn new(vol: &'a LabelVolume<T>, name: &Path) -> Self {
        MemReader { vol, next: 0, name: name.to_path_buf() }
    }
}

impl<T: Label> SliceReader<T> for MemReader<'_, T> {
    fn shape(&self) -> [usize; 3] {
        self.vol.shape
    }
    fn file(&self) -> &Path {
        &self.name
    }
    fn next_slice(&mut self) -> Result<Option<Vec<T>>, InputError> {
        let [nz, ny, nx] = self.vol.shape;
        if self.next >= nz {
            return Ok(None);
        }
        let n2 = ny * nx;
        let s = self.vol.data[self.next * n2..(self.next + 1) * n2].to_vec();
        self.next += 1;
        Ok(Some(s))
    }
    fn rewind(&mut self) -> Result<(), InputError> {
        self.next = 0;
        Ok(())
    }
}
