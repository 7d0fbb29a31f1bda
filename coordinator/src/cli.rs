//! `kugel render`, `kugel probe`, `kugel info`: the one-machine commands.
