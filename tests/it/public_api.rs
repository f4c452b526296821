//! The library's public surface, pinned in `public-api.txt`.
//!
//! The test parses the sources with `syn` (no nested cargo, no rustdoc), walks the module tree from
//! `src/lib.rs` and lists every item a user of the crate can name: items of public modules, public
//! re-exports (under the re-exporting path, so a move behind a `pub use` changes nothing), the
//! variants of public enums, the items of public traits, public fields, and the public methods and
//! associated constants of inherent impls of public types. Each line is `kind path`, followed by
//! the `cfg` gates on the way (`[cfg(feature = "gpu")]`) and `[doc(hidden)]` where one applies.
//! `#[cfg(test)]` items are not part of the surface. Items that macros generate are not seen.
//!
//! When the surface changes on purpose, bless the new list:
//! `OGS_BLESS=1 cargo test --all-features --test it public_api` (or `scripts/public_api`).

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use syn::{Attribute, Item, UseTree, Visibility};

/// One module of the crate as parsed: what it defines and what it imports, public or not.
#[derive(Default)]
struct Module {
    /// Whether a user can name this module (every module on the way is `pub`).
    public: bool,
    /// Gates on the way from the crate root (`cfg(...)` and `doc(hidden)`).
    gates: Vec<String>,
    /// Named definitions: name → (kind, is `pub`, own gates, the item).
    defs: BTreeMap<String, Def>,
    /// `use` imports: local name → (absolute path, is `pub`, own gates).
    uses: Vec<Use>,
    /// Inherent impls in this module.
    impls: Vec<syn::ItemImpl>,
}

#[derive(Clone)]
struct Def {
    kind: &'static str,
    public: bool,
    gates: Vec<String>,
    item: Item,
}

struct Use {
    name: String,
    /// Absolute path from the crate root; `None` for `*` globs' name.
    target: Vec<String>,
    glob: bool,
    public: bool,
    gates: Vec<String>,
}

type ModPath = Vec<String>;

struct Crate {
    modules: BTreeMap<ModPath, Module>,
}

fn is_pub(vis: &Visibility) -> bool {
    matches!(vis, Visibility::Public(_))
}

/// `cfg(...)` and `doc(hidden)` attributes as text; `None` when the item is `cfg(test)` only.
fn gates_of(attrs: &[Attribute]) -> Option<Vec<String>> {
    let mut gates = Vec::new();
    for attr in attrs {
        let syn::Meta::List(list) = &attr.meta else {
            continue;
        };
        let tokens = list.tokens.to_string();
        if attr.path().is_ident("cfg") {
            if tokens == "test" {
                return None;
            }
            gates.push(format!("cfg({tokens})"));
        } else if attr.path().is_ident("doc") && tokens == "hidden" {
            gates.push("doc(hidden)".to_string());
        }
    }
    Some(gates)
}

fn path_attr(attrs: &[Attribute]) -> Option<String> {
    attrs.iter().find_map(|attr| {
        let syn::Meta::NameValue(nv) = &attr.meta else {
            return None;
        };
        if !nv.path.is_ident("path") {
            return None;
        }
        match &nv.value {
            syn::Expr::Lit(syn::ExprLit {
                lit: syn::Lit::Str(s),
                ..
            }) => Some(s.value()),
            _ => None,
        }
    })
}

fn item_name(item: &Item) -> Option<(&'static str, String, &Visibility, &[Attribute])> {
    Some(match item {
        Item::Const(i) => ("const", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Enum(i) => ("enum", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Fn(i) => ("fn", i.sig.ident.to_string(), &i.vis, &i.attrs),
        Item::Static(i) => ("static", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Struct(i) => ("struct", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Trait(i) => ("trait", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Type(i) => ("type", i.ident.to_string(), &i.vis, &i.attrs),
        Item::Union(i) => ("union", i.ident.to_string(), &i.vis, &i.attrs),
        _ => return None,
    })
}

impl Crate {
    fn load(src: &Path) -> Crate {
        let mut krate = Crate {
            modules: BTreeMap::new(),
        };
        let file = parse(&src.join("lib.rs"));
        krate.add_module(vec![], true, vec![], &file.items, src.to_path_buf());
        krate
    }

    /// Records module `path` with `items`; `dir` is where its child modules' files live.
    fn add_module(
        &mut self,
        path: ModPath,
        public: bool,
        gates: Vec<String>,
        items: &[Item],
        dir: PathBuf,
    ) {
        let mut module = Module {
            public,
            gates: gates.clone(),
            ..Module::default()
        };
        let mut children = Vec::new();
        for item in items {
            match item {
                Item::Mod(m) => {
                    let Some(own) = gates_of(&m.attrs) else {
                        continue;
                    };
                    let name = m.ident.to_string();
                    let mut child_gates = gates.clone();
                    child_gates.extend(own);
                    let child_public = public && is_pub(&m.vis);
                    let mut child_path = path.clone();
                    child_path.push(name.clone());
                    let (child_items, child_dir) = match &m.content {
                        Some((_, items)) => (items.clone(), dir.join(&name)),
                        None => {
                            let file = match path_attr(&m.attrs) {
                                Some(p) => dir.join(p),
                                None if dir.join(format!("{name}.rs")).exists() => {
                                    dir.join(format!("{name}.rs"))
                                }
                                None => dir.join(&name).join("mod.rs"),
                            };
                            let child_dir = if file.file_name().is_some_and(|f| f == "mod.rs") {
                                file.parent().unwrap().to_path_buf()
                            } else {
                                file.with_extension("")
                            };
                            (parse(&file).items, child_dir)
                        }
                    };
                    children.push((
                        child_path,
                        child_public,
                        child_gates,
                        child_items,
                        child_dir,
                    ));
                }
                Item::Use(u) => {
                    let Some(own) = gates_of(&u.attrs) else {
                        continue;
                    };
                    let mut flat = Vec::new();
                    flatten_use(&u.tree, &mut Vec::new(), &mut flat);
                    for (name, segments, glob) in flat {
                        module.uses.push(Use {
                            name,
                            target: absolute(&path, &segments, &children_names(items)),
                            glob,
                            public: is_pub(&u.vis),
                            gates: own.clone(),
                        });
                    }
                }
                Item::Impl(i) if i.trait_.is_none() => {
                    if gates_of(&i.attrs).is_some() {
                        module.impls.push(i.clone());
                    }
                }
                _ => {
                    if let Some((kind, name, vis, attrs)) = item_name(item)
                        && let Some(own) = gates_of(attrs)
                    {
                        module.defs.insert(
                            name,
                            Def {
                                kind,
                                public: is_pub(vis),
                                gates: own,
                                item: item.clone(),
                            },
                        );
                    }
                }
            }
        }
        self.modules.insert(path, module);
        for (p, public, gates, items, dir) in children {
            self.add_module(p, public, gates, &items, dir);
        }
    }

    /// Follows `use` chains from `path` to a definition: (module, name).
    fn resolve(&self, path: &[String], depth: usize) -> Option<(ModPath, String)> {
        if depth > 16 || path.is_empty() {
            return None;
        }
        let (name, module_path) = path.split_last().unwrap();
        let module = self.modules.get(module_path)?;
        if module.defs.contains_key(name) {
            return Some((module_path.to_vec(), name.clone()));
        }
        for u in &module.uses {
            if !u.glob && &u.name == name {
                return self.resolve(&u.target, depth + 1);
            }
        }
        for u in module.uses.iter().filter(|u| u.glob) {
            let mut p = u.target.clone();
            p.push(name.clone());
            if let Some(found) = self.resolve(&p, depth + 1) {
                return Some(found);
            }
        }
        None
    }

    /// Resolves a type path written inside module `scope` to its definition.
    fn resolve_in(&self, scope: &[String], ty: &syn::Path) -> Option<(ModPath, String)> {
        let segments: Vec<String> = ty.segments.iter().map(|s| s.ident.to_string()).collect();
        let first = segments.first()?;
        let abs = match first.as_str() {
            "crate" | "self" | "super" | "Self" => absolute(scope, &segments, &[]),
            _ => {
                let module = self.modules.get(scope)?;
                if let Some(u) = module.uses.iter().find(|u| !u.glob && &u.name == first) {
                    let mut p = u.target.clone();
                    p.extend(segments[1..].iter().cloned());
                    p
                } else {
                    let mut p = scope.to_vec();
                    p.extend(segments.iter().cloned());
                    p
                }
            }
        };
        self.resolve(&abs, 0)
    }

    /// Every publicly nameable item, one line each.
    fn public_items(&self) -> BTreeSet<String> {
        let mut out = BTreeSet::new();
        for (path, module) in &self.modules {
            if !module.public {
                continue;
            }
            if !path.is_empty() {
                out.insert(line("mod", path, &module.gates));
            }
            for (name, def) in &module.defs {
                if def.public {
                    let mut p = path.clone();
                    p.push(name.clone());
                    let mut gates = module.gates.clone();
                    gates.extend(def.gates.iter().cloned());
                    self.emit(&mut out, &p, &gates, (path.clone(), name.clone()), def);
                }
            }
            for u in module.uses.iter().filter(|u| u.public) {
                let mut gates = module.gates.clone();
                gates.extend(u.gates.iter().cloned());
                if u.glob {
                    let target = u.target.clone();
                    if let Some(m) = self.modules.get(&target) {
                        for (name, def) in m.defs.iter().filter(|(_, d)| d.public) {
                            let mut p = path.clone();
                            p.push(name.clone());
                            self.emit(&mut out, &p, &gates, (target.clone(), name.clone()), def);
                        }
                    }
                    continue;
                }
                let mut p = path.clone();
                p.push(u.name.clone());
                if self.modules.contains_key(&u.target) {
                    out.insert(line("mod_reexport", &p, &gates));
                } else if let Some((m, name)) = self.resolve(&u.target, 0) {
                    let def = &self.modules[&m].defs[&name];
                    self.emit(&mut out, &p, &gates, (m.clone(), name.clone()), def);
                } else {
                    let target = if u.target.is_empty() {
                        "?".to_string()
                    } else {
                        u.target.join("::")
                    };
                    out.insert(line(&format!("use({target})"), &p, &gates));
                }
            }
        }
        out
    }

    /// Lines for one item seen at public path `p` (its fields, variants and methods too).
    fn emit(
        &self,
        out: &mut BTreeSet<String>,
        p: &[String],
        gates: &[String],
        def_at: (ModPath, String),
        def: &Def,
    ) {
        out.insert(line(def.kind, p, gates));
        let member = |out: &mut BTreeSet<String>, kind: &str, name: String, own: Vec<String>| {
            let mut mp = p.to_vec();
            mp.push(name);
            let mut g = gates.to_vec();
            g.extend(own);
            out.insert(line(kind, &mp, &g));
        };
        match &def.item {
            Item::Struct(s) => {
                for (i, f) in s.fields.iter().enumerate() {
                    if is_pub(&f.vis)
                        && let Some(own) = gates_of(&f.attrs)
                    {
                        let name = f.ident.as_ref().map_or(i.to_string(), |id| id.to_string());
                        member(out, "field", name, own);
                    }
                }
            }
            Item::Enum(e) => {
                for v in &e.variants {
                    if let Some(own) = gates_of(&v.attrs) {
                        member(out, "variant", v.ident.to_string(), own);
                    }
                }
            }
            Item::Trait(t) => {
                for ti in &t.items {
                    let (kind, name, attrs) = match ti {
                        syn::TraitItem::Fn(f) => ("trait_fn", f.sig.ident.to_string(), &f.attrs),
                        syn::TraitItem::Const(c) => ("trait_const", c.ident.to_string(), &c.attrs),
                        syn::TraitItem::Type(t) => ("trait_type", t.ident.to_string(), &t.attrs),
                        _ => continue,
                    };
                    if let Some(own) = gates_of(attrs) {
                        member(out, kind, name, own);
                    }
                }
            }
            _ => {}
        }
        if !matches!(def.item, Item::Struct(_) | Item::Enum(_) | Item::Union(_)) {
            return;
        }
        for (scope, module) in &self.modules {
            for imp in &module.impls {
                let syn::Type::Path(tp) = &*imp.self_ty else {
                    continue;
                };
                if tp.path.segments.last().map(|s| s.ident.to_string()) != Some(def_at.1.clone()) {
                    continue;
                }
                if self.resolve_in(scope, &tp.path).as_ref() != Some(&def_at) {
                    continue;
                }
                let Some(mut impl_gates) = gates_of(&imp.attrs) else {
                    continue;
                };
                impl_gates.retain(|g| !module.gates.contains(g));
                for ii in &imp.items {
                    let (kind, name, vis, attrs) = match ii {
                        syn::ImplItem::Fn(f) => {
                            ("method", f.sig.ident.to_string(), &f.vis, &f.attrs)
                        }
                        syn::ImplItem::Const(c) => {
                            ("assoc_const", c.ident.to_string(), &c.vis, &c.attrs)
                        }
                        _ => continue,
                    };
                    if is_pub(vis)
                        && let Some(own) = gates_of(attrs)
                    {
                        let mut g = impl_gates.clone();
                        g.extend(own);
                        g.extend(module.gates.iter().filter(|x| !gates.contains(x)).cloned());
                        member(out, kind, name, g);
                    }
                }
            }
        }
    }
}

fn line(kind: &str, path: &[String], gates: &[String]) -> String {
    let mut s = format!("{kind} opengs_slam::{}", path.join("::"));
    let mut seen = BTreeSet::new();
    for g in gates {
        if seen.insert(g) {
            s.push_str(&format!(" [{g}]"));
        }
    }
    s
}

fn children_names(items: &[Item]) -> Vec<String> {
    items
        .iter()
        .filter_map(|i| match i {
            Item::Mod(m) => Some(m.ident.to_string()),
            _ => None,
        })
        .collect()
}

/// Makes a path written in module `scope` absolute (from the crate root); external crates keep
/// their first segment behind a `::` marker so they never resolve.
fn absolute(scope: &[String], segments: &[String], children: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut rest = segments;
    match segments.first().map(String::as_str) {
        Some("crate") => rest = &segments[1..],
        Some("self") | Some("Self") => {
            out = scope.to_vec();
            rest = &segments[1..];
        }
        Some("super") => {
            out = scope.to_vec();
            while rest.first().map(String::as_str) == Some("super") {
                out.pop();
                rest = &rest[1..];
            }
        }
        Some(first) if children.iter().any(|c| c == first) => out = scope.to_vec(),
        Some(first) => {
            // An external crate (std, nalgebra, ...), or a name imported into this scope.
            out = vec![format!("::{first}")];
            rest = &segments[1..];
        }
        None => {}
    }
    out.extend(rest.iter().cloned());
    out
}

/// Flattens a use tree to (local name, written path, is glob).
fn flatten_use(
    tree: &UseTree,
    prefix: &mut Vec<String>,
    out: &mut Vec<(String, Vec<String>, bool)>,
) {
    match tree {
        UseTree::Path(p) => {
            prefix.push(p.ident.to_string());
            flatten_use(&p.tree, prefix, out);
            prefix.pop();
        }
        UseTree::Name(n) => {
            let name = n.ident.to_string();
            let mut path = prefix.clone();
            if name == "self" {
                let local = prefix.last().cloned().unwrap_or_default();
                out.push((local, path, false));
            } else {
                path.push(name.clone());
                out.push((name, path, false));
            }
        }
        UseTree::Rename(r) => {
            let mut path = prefix.clone();
            if r.ident != "self" {
                path.push(r.ident.to_string());
            }
            out.push((r.rename.to_string(), path, false));
        }
        UseTree::Glob(_) => out.push((String::new(), prefix.clone(), true)),
        UseTree::Group(g) => {
            for t in &g.items {
                flatten_use(t, prefix, out);
            }
        }
    }
}

fn parse(file: &Path) -> syn::File {
    let text = fs::read_to_string(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    syn::parse_file(&text).unwrap_or_else(|e| panic!("{}: {e}", file.display()))
}

/// The public surface of the crate whose sources are in `src`, as the lines of `public-api.txt`.
pub fn public_api_lines(src: &Path) -> Vec<String> {
    // The second pass resolves uses whose first segment names an item imported into scope.
    Crate::load(src).public_items().into_iter().collect()
}

#[test]
fn public_api() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let lines = public_api_lines(&root.join("src"));
    let mut text = String::from(
        "# The public items of opengs-slam, one per line (kind, path, cfg gates), made by\n\
         # tests/it/public_api.rs. Regenerate with scripts/public_api\n\
         # (OGS_BLESS=1 cargo test --all-features --test it public_api).\n",
    );
    for l in &lines {
        text.push_str(l);
        text.push('\n');
    }
    let file = root.join("public-api.txt");
    println!("public API: {} items", lines.len());
    if std::env::var_os("OGS_BLESS").is_some() {
        fs::write(&file, &text).unwrap();
        println!("wrote {}", file.display());
        return;
    }
    let committed = fs::read_to_string(&file).unwrap_or_default();
    if committed != text {
        let old: BTreeSet<&str> = committed.lines().filter(|l| !l.starts_with('#')).collect();
        let new: BTreeSet<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
        let mut diff = String::new();
        for l in old.difference(&new) {
            diff.push_str(&format!("  - {l}\n"));
        }
        for l in new.difference(&old) {
            diff.push_str(&format!("  + {l}\n"));
        }
        panic!(
            "the public API changed ({} items now, {} in public-api.txt):\n{diff}\
             If the change is intended, bless it: scripts/public_api \
             (OGS_BLESS=1 cargo test --all-features --test it public_api) and commit public-api.txt.",
            new.len(),
            old.len()
        );
    }
}
