//! A look at a shared library before `dlopen` maps it. The dynamic loader maps the segments the
//! program headers name; a file shorter than they say (a truncated download or copy) is mapped
//! past its end and the process dies of SIGBUS on the first touch. [`check_shared_library`] reads
//! the ELF headers and refuses such a file, and one that does not export the symbol the caller
//! needs (`OrtGetApiBase` for ONNX Runtime), with an error instead of a signal.
//!
//! Only 64- and 32-bit ELF files are checked in depth (Linux and the BSDs); on other platforms the
//! file is only required to exist and be a regular file.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::error::{Error, Result};

/// The ONNX Runtime release the graphs and the `ort` API level are built for.
pub const ORT_VERSION: &str = "1.31.1";

/// What to run when ONNX Runtime cannot be found.
pub const ORT_FIX: &str = "python3 -m venv .venv && .venv/bin/pip install onnxruntime==1.31.1 \
(in the cdsmvs folder), or set ORT_DYLIB_PATH=/path/to/libonnxruntime.so.1.31.1";

/// The symbol every ONNX Runtime library exports (the entry point `ort` looks up).
pub const ORT_ENTRY_SYMBOL: &str = "OrtGetApiBase";

const PT_LOAD: u32 = 1;
const PT_DYNAMIC: u32 = 2;
const SHT_DYNSYM: u32 = 11;
/// Symbol tables larger than this are not read (ONNX Runtime's has about 10 k entries).
const MAX_SYMBOLS: u64 = 10_000_000;

fn broken(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Runtime(format!(
        "{}: not a usable shared library: {msg}; reinstall it (pip install --force-reinstall onnxruntime==1.31.1) or \
         point --ort-library / ORT_DYLIB_PATH at a complete libonnxruntime",
        path.display()
    ))
}

/// The ELF layout fields we read, for either class and byte order.
struct Elf {
    is64: bool,
    little: bool,
}

impl Elf {
    fn u16(&self, b: &[u8]) -> u16 {
        let a = [b[0], b[1]];
        if self.little {
            u16::from_le_bytes(a)
        } else {
            u16::from_be_bytes(a)
        }
    }
    fn u32(&self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.little {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        }
    }
    fn u64(&self, b: &[u8]) -> u64 {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[..8]);
        if self.little {
            u64::from_le_bytes(a)
        } else {
            u64::from_be_bytes(a)
        }
    }
    /// A word: 8 bytes in 64-bit files, 4 in 32-bit ones.
    fn word(&self, b: &[u8]) -> u64 {
        if self.is64 {
            self.u64(b)
        } else {
            u64::from(self.u32(b))
        }
    }
}

fn read_at(file: &mut File, path: &Path, offset: u64, len: u64, size: u64, what: &str) -> Result<Vec<u8>> {
    if offset.checked_add(len).is_none_or(|end| end > size) {
        return Err(broken(
            path,
            format!("its {what} ({len} bytes at offset {offset}) lies beyond the end of the {size}-byte file (truncated?)"),
        ));
    }
    let mut buf = vec![0u8; len as usize];
    file.seek(SeekFrom::Start(offset)).map_err(|e| Error::io(path, e))?;
    file.read_exact(&mut buf).map_err(|e| Error::io(path, e))?;
    Ok(buf)
}

/// Checks that `path` is a regular file and, when it is an ELF file, that its header, program
/// headers and every loaded segment lie inside the file, and (with `symbol`) that its dynamic
/// symbol table defines `symbol`. A file that is not ELF at all is refused on ELF platforms.
pub fn check_shared_library(path: &Path, symbol: Option<&str>) -> Result<()> {
    let meta = std::fs::metadata(path)
        .map_err(|e| Error::Runtime(format!("{}: {e}; {}", path.display(), ORT_FIX)))?;
    if meta.is_dir() {
        return Err(Error::Runtime(format!(
            "{} is a folder; give the library file itself (e.g. {}/libonnxruntime.so.1.31.1)",
            path.display(),
            path.display()
        )));
    }
    if !meta.is_file() {
        return Err(Error::Runtime(format!("{} is not a regular file", path.display())));
    }
    let elf_platform =
        cfg!(any(target_os = "linux", target_os = "freebsd", target_os = "openbsd", target_os = "netbsd"));
    if !elf_platform {
        return Ok(());
    }
    let size = meta.len();
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let ident = read_at(&mut file, path, 0, 16.min(size), size, "identification")?;
    if ident.len() < 16 || &ident[..4] != b"\x7fELF" {
        return Err(broken(path, "it is not an ELF file (no \\x7fELF magic)"));
    }
    let is64 = match ident[4] {
        1 => false,
        2 => true,
        c => return Err(broken(path, format!("unknown ELF class {c}"))),
    };
    let little = match ident[5] {
        1 => true,
        2 => false,
        d => return Err(broken(path, format!("unknown ELF data encoding {d}"))),
    };
    let elf = Elf { is64, little };
    let header_len = if is64 { 64 } else { 52 };
    let h = read_at(&mut file, path, 0, header_len, size, "ELF header")?;
    let (phoff, shoff, rest) = if is64 {
        (elf.u64(&h[32..]), elf.u64(&h[40..]), &h[52..])
    } else {
        (u64::from(elf.u32(&h[28..])), u64::from(elf.u32(&h[32..])), &h[40..])
    };
    let (phentsize, phnum) = (u64::from(elf.u16(&rest[2..])), u64::from(elf.u16(&rest[4..])));
    let (shentsize, shnum) = (u64::from(elf.u16(&rest[6..])), u64::from(elf.u16(&rest[8..])));
    let e_type = elf.u16(&h[16..]);
    if e_type != 3 {
        return Err(broken(path, format!("it is an ELF file of type {e_type}, not a shared object (3)")));
    }
    let min_ph = if is64 { 56 } else { 32 };
    if phnum == 0 || phentsize < min_ph {
        return Err(broken(path, format!("it has {phnum} program headers of {phentsize} bytes")));
    }
    let ph = read_at(&mut file, path, phoff, phnum * phentsize, size, "program header table")?;
    let mut has_dynamic = false;
    for (i, p) in ph.chunks_exact(phentsize as usize).enumerate() {
        let p_type = elf.u32(p);
        let (offset, filesz) = if is64 {
            (elf.u64(&p[8..]), elf.u64(&p[32..]))
        } else {
            (u64::from(elf.u32(&p[4..])), u64::from(elf.u32(&p[16..])))
        };
        has_dynamic |= p_type == PT_DYNAMIC;
        if (p_type == PT_LOAD || p_type == PT_DYNAMIC) && offset.checked_add(filesz).is_none_or(|e| e > size)
        {
            return Err(broken(
                path,
                format!(
                    "segment {i} spans bytes {offset}..{} but the file has {size} bytes (truncated?)",
                    offset.saturating_add(filesz)
                ),
            ));
        }
    }
    if !has_dynamic {
        return Err(broken(path, "it has no dynamic segment, so it exports nothing"));
    }
    let Some(symbol) = symbol else { return Ok(()) };
    let min_sh = if is64 { 64 } else { 40 };
    if shoff == 0 || shnum == 0 || shentsize < min_sh {
        return Err(broken(path, format!("it has no section headers to find {symbol} in")));
    }
    let sh = read_at(&mut file, path, shoff, shnum * shentsize, size, "section header table")?;
    let section = |i: usize| -> Option<(u32, u64, u64, u32, u64)> {
        let s = sh.chunks_exact(shentsize as usize).nth(i)?;
        let sh_type = elf.u32(&s[4..]);
        if is64 {
            Some((sh_type, elf.u64(&s[24..]), elf.u64(&s[32..]), elf.u32(&s[40..]), elf.u64(&s[56..])))
        } else {
            Some((
                sh_type,
                u64::from(elf.u32(&s[16..])),
                u64::from(elf.u32(&s[20..])),
                elf.u32(&s[24..]),
                u64::from(elf.u32(&s[36..])),
            ))
        }
    };
    let dynsym = (0..shnum as usize).filter_map(section).find(|s| s.0 == SHT_DYNSYM);
    let Some((_, sym_off, sym_size, link, entsize)) = dynsym else {
        return Err(broken(path, format!("it has no dynamic symbol table, so no {symbol}")));
    };
    let min_sym = if is64 { 24 } else { 16 };
    if entsize < min_sym || sym_size / entsize > MAX_SYMBOLS {
        return Err(broken(path, format!("its dynamic symbol table has entries of {entsize} bytes")));
    }
    let Some((_, str_off, str_size, _, _)) = section(link as usize) else {
        return Err(broken(
            path,
            format!("its symbol table names string table {link}, which does not exist"),
        ));
    };
    let syms = read_at(&mut file, path, sym_off, sym_size, size, "dynamic symbol table")?;
    let strs = read_at(&mut file, path, str_off, str_size, size, "dynamic string table")?;
    let want = symbol.as_bytes();
    for s in syms.chunks_exact(entsize as usize) {
        let name = elf.u32(s) as usize;
        // st_shndx: 0 is an undefined (imported) symbol.
        let shndx = if is64 { elf.u16(&s[6..]) } else { elf.u16(&s[14..]) };
        let value = if is64 { elf.word(&s[8..]) } else { elf.word(&s[4..]) };
        let end = name.checked_add(want.len());
        if shndx != 0
            && value != 0
            && end.is_some_and(|e| e < strs.len() && &strs[name..e] == want && strs[e] == 0)
        {
            return Ok(());
        }
    }
    Err(broken(path, format!("it does not define {symbol}; is it ONNX Runtime?")))
}

/// [`check_shared_library`] for an ONNX Runtime library (it must define [`ORT_ENTRY_SYMBOL`]).
pub fn check_onnxruntime_library(path: &Path) -> Result<()> {
    check_shared_library(path, Some(ORT_ENTRY_SYMBOL))
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// A shared library every Linux test machine has: this test binary's own libc.
    fn libc() -> Option<std::path::PathBuf> {
        let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
        maps.lines()
            .filter_map(|l| l.split_whitespace().nth(5))
            .find(|p| p.contains("libc.so") || p.contains("libc-"))
            .map(std::path::PathBuf::from)
    }

    #[test]
    fn a_real_library_passes_and_a_truncated_one_does_not() {
        let Some(lib) = libc() else {
            eprintln!("skipping: no libc mapped");
            return;
        };
        check_shared_library(&lib, Some("malloc")).unwrap();
        let e = check_shared_library(&lib, Some(ORT_ENTRY_SYMBOL)).unwrap_err().to_string();
        assert!(e.contains("does not define OrtGetApiBase"), "{e}");
        let bytes = std::fs::read(&lib).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for keep in [0, 10, 64, 1000, bytes.len() / 2, bytes.len() - 1] {
            let p = dir.path().join("libtrunc.so");
            std::fs::write(&p, &bytes[..keep]).unwrap();
            let e = check_shared_library(&p, Some("malloc")).unwrap_err().to_string();
            assert!(e.contains("libtrunc.so"), "{keep}: {e}");
        }
        let e = check_shared_library(dir.path(), None).unwrap_err().to_string();
        assert!(e.contains("is a folder"), "{e}");
        let e = check_shared_library(&dir.path().join("none.so"), None).unwrap_err().to_string();
        assert!(e.contains("none.so") && e.contains("No such file"), "{e}");
    }
}
