"""The output directory as a dataset repository: the card's YAML header (what the Hugging Face
Hub and ``datasets.load_dataset(OUT)`` read) and ``croissant.json`` (MLCommons Croissant 1.0),
both written at pack time from the typed split statistics and the shard manifests, and the
checks ``instrack verify`` runs on them.

The header names every shard of each split under the release's split names and declares the
features (so ``datasets`` infers nothing from the first samples and a split whose clips differ
in length loads: a sample's absent frames are None). Croissant describes every tar with its
sha256, the manifests, and per split one RecordSet of samples (the JSON record) and one per
frame member (the sample's key, the frame's index, the image), the licenses and the citation.
"""

from __future__ import annotations

import json
from pathlib import Path

from .. import __version__
from ..textsources import SOURCES

#: the name a Hub config and its features use
CONFIG_NAME = "default"

#: what each per-frame member is: (Hugging Face dtype, Croissant encoding, description, the
#: name of its record set after the split's)
MEMBERS = {
    "jpg": ("image", "image/jpeg", "the frame's RGB image, (H, W, 3) uint8 JPEG", "rgb"),
    "inst.png": ("image", "image/png",
                 "instance-ID map: (H, W) uint16 16-bit PNG, the ScanNet++ objectId, "
                 "0 = background (ids go above 255: decode as 16-bit)", "instance"),
    "depth.png": ("image", "image/png",
                  "rendered depth: (H, W) uint16 16-bit PNG in millimetres, 0 = no surface",
                  "depth"),
    "valid.png": ("image", "image/png",
                  "usable pixels: (H, W) uint8 PNG, 255 = usable, 0 = anonymized", "valid"),
    "lidar.png": ("image", "image/png",
                  "sensor depth: (192, 256) uint16 16-bit PNG in millimetres, 0 = invalid "
                  "(frames with lidar: true)", "lidar"),
    "p2f.zrle": ("binary", "application/octet-stream",
                 "pixel-to-face map: P2F1 runs, deflated (instrack.data.decode_p2f: (H, W) "
                 "int32 face id, -1 = none)", "pix2face"),
}

#: the scans' home (the dataset's own address is wherever its directory is published)
SCANNETPP_SITE = "https://kaldir.vc.in.tum.de/scannetpp/"
SCANNETPP_TERMS = "https://kaldir.vc.in.tum.de/scannetpp/static/scannetpp-terms-of-use.pdf"
LICENSES = [
    {"name": "ScanNet++ Terms of Use (everything derived from ScanNet++)", "url": SCANNETPP_TERMS},
    {"name": "CC BY-NC 4.0 (L3DD referring expressions; part of them Llama 3.2 output under "
             "the Llama 3.2 license: " + SOURCES["l3dd"]["license"].split("license: ", 1)[-1] + ")",
     "url": "https://creativecommons.org/licenses/by-nc/4.0/"},
    {"name": "SURPRISE3D referring expressions: " + SOURCES["surprise3d"]["license"],
     "url": "https://github.com/liziwennba/SURPRISE3D"},
]
CITATION = ("@inproceedings{yeshwanth2023scannetpp, title={ScanNet++: A High-Fidelity Dataset "
            "of 3D Indoor Scenes}, author={Yeshwanth, Chandan and Liu, Yueh-Cheng and "
            "Nie{\\ss}ner, Matthias and Dai, Angela}, booktitle={ICCV}, year={2023}}")
DESCRIPTION = (
    "InsTrack, regenerated with instrack: multi-view, 3D-consistent instance masks with "
    "point, box, mask and text prompts made from ScanNet++ scans, for the Promptable Instance "
    "Spatial Tracking task of the G2TAM paper (whose data is not public; cite it with "
    "ScanNet++). One WebDataset sample per clip: a JSON record (frames, cameras, poses, "
    "objects, prompts, provenance) and per frame an RGB JPEG, a 16-bit instance-ID PNG, a "
    "16-bit depth PNG in mm, a validity PNG, optionally the LiDAR and a pixel-to-face map.")


def size_category(n: int) -> str:
    """The Hub's ``size_categories`` value for ``n`` rows."""
    for hi, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                     (1_000_000, "100K<n<1M")):
        if n < hi:
            return name
    return "1M<n<10M"


def hub_features(stats) -> list[dict]:
    """The Hub's feature list for every split of ``stats``: the record, every frame's members
    up to the longest sample, the sample's key and shard (what the webdataset builder adds)."""
    n = max((st.frames_per_sample.get("max", 0) for _, st in stats), default=0)
    kinds = [m for m in MEMBERS if any(m in st.members for _, st in stats)]
    feats = [{"name": "json", "dtype": "json"}]
    feats += [{"name": f"f{i:03d}.{m}", "dtype": MEMBERS[m][0]} for i in range(n) for m in kinds]
    return feats + [{"name": "__key__", "dtype": "string"}, {"name": "__url__", "dtype": "string"}]


def hub_metadata(stats, manifests: dict) -> dict:
    """The card's YAML header as data (``manifests``: {split: its wids manifest}); a split
    with no sample is left out (the Hub has no empty splits)."""
    total = sum(st.samples for _, st in stats)
    return {
        "pretty_name": "InsTrack (regenerated with instrack)",
        "license": "other", "license_name": "scannetpp-terms-of-use",
        "license_link": SCANNETPP_TERMS,
        "task_categories": ["image-segmentation", "mask-generation", "depth-estimation"],
        "tags": ["promptable-instance-tracking", "scannetpp", "multi-view", "instance-masks",
                 "referring-expressions", "webdataset", "instrack"],
        "size_categories": [size_category(total)],
        "configs": [{"config_name": CONFIG_NAME, "data_files": [
            {"split": sp, "path": [f"shards/{s['url']}" for s in manifests[sp]["shardlist"]]}
            for sp, st in stats if st.samples]}],
        "dataset_info": {"config_name": CONFIG_NAME, "features": hub_features(stats),
                         "splits": [{"name": sp, "num_examples": st.samples,
                                     "num_bytes": sum(s["filesize"]
                                                      for s in manifests[sp]["shardlist"])}
                                    for sp, st in stats if st.samples]},
    }


def yaml_text(obj, indent: int = 0) -> str:
    """Block-style YAML of dicts, lists and scalars (strings double-quoted, as JSON: a YAML
    subset any parser reads the same way)."""
    pad = "  " * indent
    if isinstance(obj, dict):
        out = []
        for k, v in obj.items():
            if isinstance(v, (dict, list)) and v:
                out.append(f"{pad}{k}:\n{yaml_text(v, indent + 1)}")
            else:
                out.append(f"{pad}{k}: {_scalar(v)}")
        return "\n".join(out)
    if isinstance(obj, list):
        out = []
        for v in obj:
            if isinstance(v, (dict, list)) and v:
                body = yaml_text(v, indent + 1)
                out.append(f"{pad}- {body.lstrip()}")
            else:
                out.append(f"{pad}- {_scalar(v)}")
        return "\n".join(out)
    return pad + _scalar(obj)


def _scalar(v) -> str:
    if isinstance(v, (dict, list)):
        return "{}" if isinstance(v, dict) else "[]"
    return json.dumps(v)


def card_header(stats, manifests: dict) -> str:
    """The YAML front matter the card starts with."""
    return "---\n" + yaml_text(hub_metadata(stats, manifests)) + "\n---\n\n"


def split_header(text: str) -> tuple[str, str]:
    """A card's (YAML header, body); the header is empty when the card has none."""
    if text.startswith("---\n"):
        end = text.find("\n---\n", 4)
        if end > 0:
            return text[4:end], text[end + 5:].lstrip("\n")
    return "", text


# ---------------------------------------------------------------------------------------------
# Croissant
def _ref(i: str) -> dict:
    return {"@id": i}


def _field(rs: str, name: str, dtype: str, file_set: str, prop: str, regex: str | None = None,
           description: str | None = None) -> dict:
    src = {"fileSet": _ref(file_set), "extract": {"fileProperty": prop}}
    if regex:
        src["transform"] = {"regex": regex}
    f = {"@type": "cr:Field", "@id": f"{rs}/{name}", "name": name, "dataType": dtype,
         "source": src}
    if description:
        f["description"] = description
    return f


def _split_nodes(sp: str, st, manifest: dict) -> tuple[list, list]:
    """One split's distribution (its tars, their file sets by member) and record sets."""
    tars = [f"files/{s['url']}" for s in manifest["shardlist"]]
    dist = [{"@type": "cr:FileObject", "@id": tid, "name": tid,
             "contentUrl": f"shards/{s['url']}", "contentSize": f"{s['filesize']} B",
             "encodingFormat": "application/x-tar", "sha256": s["sha256"],
             "description": f"WebDataset shard of {sp}: {s['nsamples']} samples"}
            for tid, s in zip(tars, manifest["shardlist"])]
    dist.append({"@type": "cr:FileSet", "@id": f"files/{sp}/*.json", "name": f"{sp} records",
                 "containedIn": [_ref(t) for t in tars], "encodingFormat": "application/json",
                 "includes": "*.json"})
    sets = [{"@type": "cr:RecordSet", "@id": sp, "name": sp,
             "description": f"the samples of {sp} ({st.samples}): one per clip, its JSON record "
                            "(schemas/sample.schema.json)",
             "key": _ref(f"{sp}/key"),
             "field": [_field(sp, "key", "sc:Text", f"files/{sp}/*.json", "filename",
                              r"^([^.]+)\.json$",
                              "the sample's key, <scene>_<clip:04d>"),
                       _field(sp, "json", "sc:Text", f"files/{sp}/*.json", "content",
                              description="the sample's record, JSON")]}]
    for m in (m for m in MEMBERS if m in st.members):
        _, enc, what, record = MEMBERS[m]
        fs, rs = f"files/{sp}/*.{m}", f"{sp}_{record}"
        dist.append({"@type": "cr:FileSet", "@id": fs, "name": f"{sp} {m} members",
                     "containedIn": [_ref(t) for t in tars],
                     "encodingFormat": enc, "includes": f"*.{m}"})
        pat = r"^([^.]+)\.f\d+\." + m.replace(".", r"\.") + "$"
        fpat = r"^[^.]+\.f(\d+)\." + m.replace(".", r"\.") + "$"
        dtype = "sc:ImageObject" if enc.startswith("image/") else "sc:Text"
        sets.append({"@type": "cr:RecordSet", "@id": rs, "name": rs,
                     "description": f"{sp}: one record per frame of a sample, {what}",
                     "field": [_field(rs, "key", "sc:Text", fs, "filename", pat,
                                      "the key of the sample the frame belongs to"),
                               _field(rs, "frame", "sc:Integer", fs, "filename", fpat,
                                      "the frame's index in its sample (fNNN)"),
                               _field(rs, "image" if dtype == "sc:ImageObject" else "data",
                                      dtype, fs, "content", description=what)]})
    return dist, sets


def croissant(stats, manifests: dict, date: str | None = None) -> dict:
    """``croissant.json`` as data: the manifests and every tar with their sha256,
    per split the samples' and the frame members' record sets."""
    dist = [{"@type": "cr:FileObject", "@id": f"files/{sp}.json", "name": f"{sp} manifest",
             "contentUrl": f"shards/{sp}.json", "encodingFormat": "application/json",
             "sha256": manifests[sp]["_sha256"],
             "description": f"wids manifest of {sp}: every shard's url, samples, size, sha256"}
            for sp, _ in stats]
    sets = []
    for sp, st in stats:
        if not st.samples:  # an empty split: its manifest only
            continue
        d, r = _split_nodes(sp, st, manifests[sp])
        dist += d
        sets += r
    doc = {"@context": CONTEXT, "@type": "sc:Dataset",
           "name": "InsTrack-regenerated", "description": DESCRIPTION,
           "conformsTo": "http://mlcommons.org/croissant/1.0",
           "citeAs": CITATION, "license": [lic["url"] for lic in LICENSES],
           "url": SCANNETPP_SITE,
           "version": __version__, "distribution": dist, "recordSet": sets}
    if date:
        doc["datePublished"] = date
    return doc


def write_publication(out_root: Path, stats) -> dict:
    """Write ``croissant.json`` beside the shards; returns the manifests (with their sha256)
    for the card's header."""
    from ..units import sha256_path, write_json_atomic

    out = Path(out_root)
    manifests = {sp: dict(json.loads((out / "shards" / f"{sp}.json").read_text()),
                          _sha256=sha256_path(out / "shards" / f"{sp}.json"))
                 for sp, _ in stats}
    write_json_atomic(out / "croissant.json", croissant(stats, manifests))
    return manifests


def check_publication(out_root: Path) -> list[str]:
    """What ``instrack verify`` finds wrong with the card's header and ``croissant.json``
    against the manifests: [] = both name every shard with the manifest's checksum (the
    shards against their manifest are :func:`instrack.shards.verify_split`'s; no tar is
    hashed twice), the manifests' own checksums against their files."""
    import hashlib

    from ..remote import as_location
    from ..shards import read_manifest

    loc = as_location(out_root)
    splits = dataset_splits(loc)
    manifests = {sp: read_manifest(loc, sp) for sp in splits}
    expect = {sp: {f"shards/{s['url']}": s["sha256"] for s in m["shardlist"]}
              for sp, m in manifests.items()}
    listed = {sp: list(e) for sp, e in expect.items()}
    problems = []
    card = loc.join("README.md")
    header = (_header_files(loc.read_bytes("README.md").decode())
              if loc.exists("README.md") else None)
    if header is None:
        problems.append(f"{card}: no dataset-repository header (configs / data_files; a "
                        "dataset packed before instrack wrote one: `instrack run` again packs it)")
    else:
        for sp in splits:
            if sorted(header.get(sp, [])) != sorted(listed[sp]):
                problems.append(f"{card}: the header's {sp} files are not the manifest's shards")
    cpath = loc.join("croissant.json")
    if not loc.exists("croissant.json"):
        return problems + [f"{cpath}: missing (`instrack run` again writes it with the shards)"]
    try:
        doc = json.loads(loc.read_bytes("croissant.json"))
    except (OSError, ValueError) as exc:
        return problems + [f"{cpath}: unreadable ({exc})"]
    objs = {d["contentUrl"]: d for d in doc.get("distribution", []) if "contentUrl" in d}
    for sp in splits:
        want = {**expect[sp], f"shards/{sp}.json": hashlib.sha256(
            loc.read_bytes(f"shards/{sp}.json")).hexdigest()}
        for url, sha in want.items():
            d = objs.get(url)
            if d is None:
                problems.append(f"{cpath}: {url} is not in its distribution")
            elif sha != d.get("sha256"):
                problems.append(f"{cpath}: {url}: sha256 differs from croissant.json")
    return problems


def dataset_splits(root) -> list[str]:
    """The splits a dataset directory or URL has manifests for (a URL cannot be listed: the
    release's split names are tried, then any the card's header names)."""
    from ..remote import as_location

    loc = as_location(root)
    if not loc.url:
        return sorted(p.stem for p in (loc.root / "shards").glob("*.json"))
    names = {"nvs_sem_train", "nvs_sem_val"}
    if loc.exists("README.md"):
        names |= set(_header_files(loc.read_bytes("README.md").decode()) or {})
    return sorted(n for n in names if loc.exists(f"shards/{n}.json"))


def _header_files(text: str) -> dict | None:
    """{split: [files]} the card header's config names (None: no header). Reads the header
    this module writes (``- split: "x"`` then ``path:`` items), without a YAML library."""
    head, _ = split_header(text)
    if "configs:" not in head:
        return None
    files: dict = {}
    split = None
    for line in head.splitlines():
        s = line.strip()
        if s.startswith("- split:"):
            split = json.loads(s.split(":", 1)[1])
            files[split] = []
        elif split is not None and s.startswith("- ") and not s.startswith("- name"):
            val = s[2:].strip()
            if val.startswith('"'):
                files[split].append(json.loads(val))
        elif s.startswith("dataset_info:"):
            break
    return files


#: Croissant 1.0's JSON-LD context (the spec's, as mlcroissant writes it)
CONTEXT = {
    "@language": "en", "@vocab": "https://schema.org/", "citeAs": "cr:citeAs",
    "column": "cr:column", "conformsTo": "dct:conformsTo", "cr": "http://mlcommons.org/croissant/",
    "rai": "http://mlcommons.org/croissant/RAI/", "data": {"@id": "cr:data", "@type": "@json"},
    "dataType": {"@id": "cr:dataType", "@type": "@vocab"}, "dct": "http://purl.org/dc/terms/",
    "equivalentProperty": "cr:equivalentProperty",
    "examples": {"@id": "cr:examples", "@type": "@json"}, "extract": "cr:extract",
    "field": "cr:field", "fileProperty": "cr:fileProperty", "fileObject": "cr:fileObject",
    "fileSet": "cr:fileSet", "format": "cr:format", "includes": "cr:includes",
    "isLiveDataset": "cr:isLiveDataset", "jsonPath": "cr:jsonPath", "key": "cr:key",
    "md5": "cr:md5", "parentField": "cr:parentField", "path": "cr:path",
    "recordSet": "cr:recordSet", "references": "cr:references", "regex": "cr:regex",
    "repeated": "cr:repeated", "replace": "cr:replace", "samplingRate": "cr:samplingRate",
    "sc": "https://schema.org/", "separator": "cr:separator", "source": "cr:source",
    "subField": "cr:subField", "transform": "cr:transform",
}
