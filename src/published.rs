//! The authors' three published checkpoints: where they are, their pinned files, what each was
//! trained on and the terms they come with (python/cdsmvs/published.py pins the same files).

/// The authors' repository, whose `pretrained/NAME/FILE` hold the checkpoints.
pub const DEFAULT_BASE_URL: &str = "https://raw.githubusercontent.com/TruongKhang/cds-mvsnet/main";

/// The terms of every published set.
pub const TERMS: &str =
    "the authors' release without a licence: for research and comparison, never redistributed";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PinnedFile {
    pub name: &'static str,
    pub size: u64,
    pub sha256: &'static str,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Published {
    pub name: &'static str,
    /// The weights among [`Published::files`].
    pub checkpoint: &'static str,
    pub files: [PinnedFile; 2],
    pub trained_on: &'static str,
}

impl Published {
    pub fn checkpoint_file(&self) -> &PinnedFile {
        self.files.iter().find(|f| f.name == self.checkpoint).unwrap_or(&self.files[0])
    }
}

pub const PUBLISHED: [Published; 3] = [
    Published {
        name: "both_dtu_blended",
        checkpoint: "cds_mvsnet.ckpt",
        files: [
            PinnedFile {
                name: "cds_mvsnet.ckpt",
                size: 4_088_138,
                sha256: "741c34aeef53a2a6a3a8a0dc50d105b0f6bd7ad14d6288bca5ca4cd18ac4be43",
            },
            PinnedFile {
                name: "config.json",
                size: 2350,
                sha256: "0b622b5c1a112352f6f69fafe8caa130af0c45942a13e486fc55a17072d40a65",
            },
        ],
        trained_on: "DTU and BlendedMVS together (the paper's best)",
    },
    Published {
        name: "dtu_only",
        checkpoint: "checkpoint-epoch24.pth",
        files: [
            PinnedFile {
                name: "checkpoint-epoch24.pth",
                size: 4_087_882,
                sha256: "b4d9cae57b1f7771922046a253e1119c274e1865ca2116b74d183d3c0443c1bf",
            },
            PinnedFile {
                name: "config.json",
                size: 1825,
                sha256: "0491697453d840b6c2312bfcf2d3d64e59c5814c581bf95487ba8f53f1aa7529",
            },
        ],
        trained_on: "DTU only",
    },
    Published {
        name: "fine_tuning_on_blended",
        checkpoint: "cds_mvsnet.ckpt",
        files: [
            PinnedFile {
                name: "cds_mvsnet.ckpt",
                size: 4_083_210,
                sha256: "26ceba0052599c24060903fc1e2b3ae932645a3b0057c1ceeb7ebde7744d9b95",
            },
            PinnedFile {
                name: "config.json",
                size: 1851,
                sha256: "5f87190ba7aa574903f2688293d9b685c42baecb2104af7c9989ae70f8266a1d",
            },
        ],
        trained_on: "DTU, then fine-tuned on BlendedMVS",
    },
];

/// The published set called `name`.
pub fn lookup(name: &str) -> Option<&'static Published> {
    PUBLISHED.iter().find(|p| p.name == name)
}

/// The published names, for messages.
pub fn names() -> String {
    PUBLISHED.iter().map(|p| p.name).collect::<Vec<_>>().join(", ")
}
