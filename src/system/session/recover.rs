//! Finishing or undoing a save that a crash interrupted, before a session folder is loaded or
//! saved again. A save writes `.NAME.saving`, then renames `NAME` to `.NAME.old`, the staging
//! folder to `NAME`, and removes `.NAME.old` (the [module docs](super)); a kill between any two
//! of those steps leaves one of the states handled here. The newest *complete* session wins: a
//! staging folder whose manifest and every file check out is moved in (the save had finished
//! writing); an incomplete one is removed; a previous session renamed aside comes back when
//! there is no `NAME`. Nothing that is not complete is ever made `NAME`.

use std::path::Path;

use crate::error::Result;

use super::load::verify_complete;
use super::save::{remove_dir_if_present, replace, sibling};

/// What [`recover_interrupted_save`] found and did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Recovery {
    /// No trace of an interrupted save.
    Nothing,
    /// The save had written every file: its folder was moved in as `NAME`.
    CompletedSave,
    /// The save had not finished writing: its folder was removed, `NAME` (if any) kept.
    DiscardedIncompleteSave,
    /// `NAME` was missing (the kill came between the two renames): the previous session, set
    /// aside, was moved back.
    RestoredPrevious,
    /// Only the set-aside previous session was left over beside a complete `NAME`: removed.
    RemovedSetAside,
}

/// Brings `dir` (a session folder, present or not) to the newest complete session its
/// interrupted save left (module docs), and logs what it did.
pub(crate) fn recover_interrupted_save(dir: &Path) -> Result<Recovery> {
    let staging = sibling(dir, "saving")?;
    let old = sibling(dir, "old")?;
    let mut recovery = Recovery::Nothing;
    if staging.exists() {
        match verify_complete(&staging) {
            Ok(()) => {
                replace(&staging, dir)?;
                recovery = Recovery::CompletedSave;
            }
            Err(e) => {
                tracing::debug!(error = %e, "interrupted save is incomplete");
                remove_dir_if_present(&staging)?;
                recovery = Recovery::DiscardedIncompleteSave;
            }
        }
    }
    if old.exists() {
        if dir.exists() {
            // `NAME` only ever comes from renaming a complete staging folder.
            if verify_complete(dir).is_ok() {
                remove_dir_if_present(&old)?;
                if recovery == Recovery::Nothing {
                    recovery = Recovery::RemovedSetAside;
                }
            } else {
                tracing::warn!(
                    dir = %dir.display(),
                    "session folder does not check out and a previous one is set aside: left both as they are"
                );
            }
        } else if verify_complete(&old).is_ok() {
            std::fs::rename(&old, dir).map_err(|e| crate::error::Error::io(dir, e))?;
            recovery = Recovery::RestoredPrevious;
        }
    }
    if recovery != Recovery::Nothing {
        tracing::warn!(dir = %dir.display(), ?recovery, "recovered from an interrupted session save");
    }
    Ok(recovery)
}
