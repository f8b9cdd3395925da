//! Reading typed fields out of an `.npz` archive, with every failure mapped to a
//! [`Problem`] that names the field. The `.npy` header is checked before any data is read,
//! so a corrupted header cannot make the reader allocate more than the archive holds.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use ndarray::ArrayD;
use ndarray_npy::ReadNpyExt;
use zip::ZipArchive;

use crate::{DataError, Problem, field_err};

/// Largest array the reader accepts (bytes).
const MAX_ARRAY_BYTES: u64 = 16 << 30;

/// An array's values, converted from whichever dtype the file used.
#[derive(Debug, Clone)]
pub(crate) enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    Bool(Vec<bool>),
    U8(Vec<u8>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U32(Vec<u32>),
    U64(Vec<u64>),
}

/// One field of an archive.
#[derive(Debug, Clone)]
pub(crate) struct Field {
    pub name: String,
    pub descr: String,
    pub shape: Vec<usize>,
    pub values: Values,
}

pub(crate) struct Archive {
    path: PathBuf,
    zip: ZipArchive<BufReader<File>>,
}

/// `(descr, shape)` from the text of a `.npy` header dict.
fn parse_header_dict(text: &str) -> Option<(String, bool, Vec<usize>)> {
    let after = |key: &str| text.find(key).map(|i| &text[i + key.len()..]);
    let d = after("'descr':")?.trim_start();
    let quote = d.chars().next().filter(|c| *c == '\'' || *c == '"')?;
    let descr = d[1..].split(quote).next()?.to_owned();
    let fortran = after("'fortran_order':")?.trim_start().starts_with("True");
    let s = after("'shape':")?.trim_start().strip_prefix('(')?;
    let inner = s.split(')').next()?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| p.trim_end_matches('L').parse::<usize>().ok())
        .collect::<Option<Vec<_>>>()?;
    Some((descr, fortran, shape))
}

fn itemsize(descr: &str) -> Option<u64> {
    match descr {
        "<f4" | "<i4" | "<u4" => Some(4),
        "<f8" | "<i8" | "<u8" => Some(8),
        "|b1" | "|u1" | "<u1" => Some(1),
        _ => None,
    }
}

impl Archive {
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let file = File::open(path).map_err(|source| DataError::Io {
            path: path.to_owned(),
            source,
        })?;
        let zip = ZipArchive::new(BufReader::new(file)).map_err(|e| DataError::Archive {
            path: path.to_owned(),
            detail: e.to_string(),
        })?;
        Ok(Self {
            path: path.to_owned(),
            zip,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Field names, without the `.npy` suffix.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .zip
            .file_names()
            .map(|n| n.strip_suffix(".npy").unwrap_or(n).to_owned())
            .collect();
        v.sort();
        v
    }

    fn entry_name(&self, field: &str) -> Option<String> {
        let with = format!("{field}.npy");
        self.zip
            .file_names()
            .find(|n| *n == with || *n == field)
            .map(str::to_owned)
    }

    /// Reads a field of the shape `want` (`None` entries match any size); `Ok(None)` if it
    /// is absent.
    pub fn read_opt(
        &mut self,
        field: &str,
        want: &[Option<usize>],
    ) -> Result<Option<Field>, DataError> {
        let f = self.read_any_opt(field)?;
        if let Some(f) = &f {
            f.expect_shape(&self.path, want)?;
        }
        Ok(f)
    }

    /// Reads a required field of the shape `want`.
    pub fn read(&mut self, field: &str, want: &[Option<usize>]) -> Result<Field, DataError> {
        let f = self.read_any(field)?;
        f.expect_shape(&self.path, want)?;
        Ok(f)
    }

    /// Reads a field of any shape; `Ok(None)` if it is absent.
    fn read_any_opt(&mut self, field: &str) -> Result<Option<Field>, DataError> {
        let Some(entry) = self.entry_name(field) else {
            return Ok(None);
        };
        let path = self.path.clone();
        let unreadable = |detail: String| field_err(&path, field, Problem::Unreadable(detail));

        // Check the header against the entry's size before reading any data.
        let (descr, shape) = {
            let mut f = self
                .zip
                .by_name(&entry)
                .map_err(|e| unreadable(e.to_string()))?;
            let size = f.size();
            let mut head = [0u8; 10];
            f.read_exact(&mut head)
                .map_err(|e| unreadable(format!("no .npy header: {e}")))?;
            if &head[..6] != b"\x93NUMPY" {
                return Err(unreadable("not a .npy array (bad magic)".into()));
            }
            let (hlen, prefix) = match head[6] {
                1 => (u16::from_le_bytes([head[8], head[9]]) as usize, 10),
                2 | 3 => {
                    let mut more = [0u8; 2];
                    f.read_exact(&mut more)
                        .map_err(|e| unreadable(e.to_string()))?;
                    (
                        u32::from_le_bytes([head[8], head[9], more[0], more[1]]) as usize,
                        12,
                    )
                }
                v => return Err(unreadable(format!("unsupported .npy version {v}"))),
            };
            if hlen > 1 << 20 {
                return Err(unreadable(format!("header of {hlen} bytes")));
            }
            let mut text = vec![0u8; hlen];
            f.read_exact(&mut text)
                .map_err(|e| unreadable(format!("truncated header: {e}")))?;
            let text = String::from_utf8_lossy(&text);
            let (descr, _fortran, shape) = parse_header_dict(&text)
                .ok_or_else(|| unreadable(format!("cannot parse header {text:?}")))?;
            let Some(item) = itemsize(&descr) else {
                return Err(field_err(
                    &path,
                    field,
                    Problem::Dtype {
                        found: descr,
                        expected: "a little-endian bool, integer or float",
                    },
                ));
            };
            let elems = shape
                .iter()
                .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
            let bytes = elems.and_then(|e| e.checked_mul(item));
            match bytes {
                Some(b) if b <= MAX_ARRAY_BYTES && b + (prefix + hlen) as u64 <= size => {}
                Some(b) if b <= MAX_ARRAY_BYTES => {
                    return Err(unreadable(format!(
                        "header declares {b} data bytes but the entry holds {} (truncated file)",
                        size.saturating_sub((prefix + hlen) as u64)
                    )));
                }
                _ => return Err(unreadable(format!("shape {shape:?} is too large"))),
            }
            (descr, shape)
        };

        let f = self
            .zip
            .by_name(&entry)
            .map_err(|e| unreadable(e.to_string()))?;
        macro_rules! read {
            ($t:ty, $variant:ident) => {
                ArrayD::<$t>::read_npy(f)
                    .map(|a| Values::$variant(a.iter().copied().collect()))
                    .map_err(|e| unreadable(e.to_string()))?
            };
        }
        let values = match descr.as_str() {
            "<f4" => read!(f32, F32),
            "<f8" => read!(f64, F64),
            "|b1" => read!(bool, Bool),
            "|u1" | "<u1" => read!(u8, U8),
            "<i4" => read!(i32, I32),
            "<i8" => read!(i64, I64),
            "<u4" => read!(u32, U32),
            "<u8" => read!(u64, U64),
            _ => unreachable!("itemsize() accepted only these"),
        };
        Ok(Some(Field {
            name: field.to_owned(),
            descr,
            shape,
            values,
        }))
    }

    /// Reads a required field of any shape.
    pub fn read_any(&mut self, field: &str) -> Result<Field, DataError> {
        match self.read_any_opt(field)? {
            Some(f) => Ok(f),
            None => Err(field_err(
                &self.path,
                field,
                Problem::Missing {
                    present: self.names().join(", "),
                },
            )),
        }
    }
}

impl Field {
    fn err(&self, path: &Path, problem: Problem) -> DataError {
        field_err(path, &self.name, problem)
    }

    /// Requires a shape; `None` entries match any size.
    fn expect_shape(&self, path: &Path, want: &[Option<usize>]) -> Result<(), DataError> {
        let ok = self.shape.len() == want.len()
            && self
                .shape
                .iter()
                .zip(want)
                .all(|(s, w)| w.is_none_or(|w| w == *s));
        if ok {
            return Ok(());
        }
        let expected = format!(
            "({})",
            want.iter()
                .map(|w| w.map_or("any".to_owned(), |w| w.to_string()))
                .collect::<Vec<_>>()
                .join(", ")
        );
        Err(self.err(
            path,
            Problem::Shape {
                found: self.shape.clone(),
                expected,
            },
        ))
    }

    /// Floats (f32 or f64 in the file), all finite.
    pub fn floats(&self, path: &Path) -> Result<Vec<f32>, DataError> {
        let v: Vec<f32> = match &self.values {
            Values::F32(v) => v.clone(),
            Values::F64(v) => v.iter().map(|&x| x as f32).collect(),
            _ => {
                return Err(self.err(
                    path,
                    Problem::Dtype {
                        found: self.descr.clone(),
                        expected: "float32 or float64",
                    },
                ));
            }
        };
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.err(path, Problem::NonFinite { index }));
        }
        Ok(v)
    }

    /// 0/1 flags from bool, integer or float storage.
    pub fn flags(&self, path: &Path) -> Result<Vec<bool>, DataError> {
        let as_f64: Vec<f64> = match &self.values {
            Values::Bool(v) => return Ok(v.clone()),
            Values::U8(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::I32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Values::U32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::U64(v) => v.iter().map(|&x| x as f64).collect(),
            Values::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Values::F64(v) => v.clone(),
        };
        as_f64
            .iter()
            .enumerate()
            .map(|(index, &value)| {
                if value == 0.0 {
                    Ok(false)
                } else if value == 1.0 {
                    Ok(true)
                } else {
                    Err(self.err(path, Problem::NotBinary { index, value }))
                }
            })
            .collect()
    }

    /// Non-negative integers from integer storage.
    pub fn indices(&self, path: &Path) -> Result<Vec<u64>, DataError> {
        let signed: Vec<i128> = match &self.values {
            Values::U8(v) => v.iter().map(|&x| i128::from(x)).collect(),
            Values::I32(v) => v.iter().map(|&x| i128::from(x)).collect(),
            Values::I64(v) => v.iter().map(|&x| i128::from(x)).collect(),
            Values::U32(v) => v.iter().map(|&x| i128::from(x)).collect(),
            Values::U64(v) => v.iter().map(|&x| i128::from(x)).collect(),
            _ => {
                return Err(self.err(
                    path,
                    Problem::Dtype {
                        found: self.descr.clone(),
                        expected: "an integer type",
                    },
                ));
            }
        };
        signed
            .iter()
            .enumerate()
            .map(|(index, &v)| {
                u64::try_from(v).map_err(|_| {
                    self.err(
                        path,
                        Problem::Negative {
                            index,
                            value: v as i64,
                        },
                    )
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_dicts() {
        assert_eq!(
            parse_header_dict("{'descr': '<f4', 'fortran_order': False, 'shape': (100, 39), }"),
            Some(("<f4".into(), false, vec![100, 39]))
        );
        assert_eq!(
            parse_header_dict("{'descr': '|b1', 'fortran_order': True, 'shape': (7,), }"),
            Some(("|b1".into(), true, vec![7]))
        );
        assert_eq!(
            parse_header_dict("{'descr': '<i8', 'fortran_order': False, 'shape': (), }"),
            Some(("<i8".into(), false, vec![]))
        );
        assert_eq!(parse_header_dict("{'descr': '<i8', 'shape': (x,), }"), None);
    }
}
