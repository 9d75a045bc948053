//! How the binaries' allocator (mimalloc) keeps memory.
//!
//! The encoder's and the assignment's large buffers are allocated and freed once per layer.
//! With mimalloc's defaults, freed memory goes back to the OS after a delay and arenas are
//! committed lazily, so the next buffer of that size is fresh pages that the kernel zeroes on
//! first touch: in `perf`, about half of a 2,048 px default costmap was `clear_page_erms`.
//! Never purging and committing arenas eagerly keeps those pages in the process; a process's
//! resident memory then stays at its peak until it exits (measured in `docs/KERNELS.md`,
//! "Allocation").

/// mimalloc's `mi_option_arena_eager_commit` in the bundled mimalloc v3 (`mimalloc.h`,
/// `mi_option_e`), which libmimalloc-sys does not name.
const ARENA_EAGER_COMMIT: libmimalloc_sys::mi_option_t = 4;
/// mimalloc's `mi_option_purge_delay` (milliseconds; -1: never purge).
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// The environment variables with which a user sets these options themselves; a set one is
/// left as the user set it.
const ENV: [(&str, libmimalloc_sys::mi_option_t, i64); 2] = [
    ("MIMALLOC_PURGE_DELAY", PURGE_DELAY, -1),
    ("MIMALLOC_ARENA_EAGER_COMMIT", ARENA_EAGER_COMMIT, 1),
];

/// Makes mimalloc keep freed memory and commit its arenas eagerly, unless the environment sets
/// those options (`MIMALLOC_PURGE_DELAY`, `MIMALLOC_ARENA_EAGER_COMMIT`). Call it first thing in
/// `main` of a binary whose global allocator is mimalloc.
pub fn keep_freed_memory() {
    for (var, option, value) in ENV {
        if std::env::var_os(var).is_none() {
            // SAFETY: `mi_option_set` stores one integer in mimalloc's option table; it takes
            // no pointers, is safe to call from any thread at any time, and `option` is a
            // valid `mi_option_e` of the bundled mimalloc (checked by the test below).
            unsafe { libmimalloc_sys::mi_option_set(option, value as std::ffi::c_long) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_option_numbers_are_mimallocs_and_the_settings_take() {
        // The bundled mimalloc's defaults identify the options: a purge delay of 1,000 ms and
        // eager arena commit 2 ("on overcommitting systems"). An upgrade that renumbers the
        // options fails here instead of setting the wrong one.
        // SAFETY: `mi_option_get` reads one integer of mimalloc's option table.
        let get = |o| unsafe { libmimalloc_sys::mi_option_get(o) };
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(get(PURGE_DELAY), 1000);
        }
        if std::env::var_os("MIMALLOC_ARENA_EAGER_COMMIT").is_none() {
            assert_eq!(get(ARENA_EAGER_COMMIT), 2);
        }
        keep_freed_memory();
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            assert_eq!(get(PURGE_DELAY), -1);
        }
        if std::env::var_os("MIMALLOC_ARENA_EAGER_COMMIT").is_none() {
            assert_eq!(get(ARENA_EAGER_COMMIT), 1);
        }
    }
}
