//! The few things read from COLMAP's SQLite database: which id each image got.

use std::collections::BTreeMap;
use std::path::Path;

use rusqlite::{Connection, OpenFlags};

use crate::error::SfmError;

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DbImage {
    pub image_id: u32,
    pub camera_id: u32,
}

fn db_error(e: rusqlite::Error) -> SfmError {
    SfmError::Tool {
        step: "database".into(),
        message: e.to_string(),
    }
}

/// Image name → (image id, camera id), as `feature_extractor` assigned them.
pub(crate) fn read_images(path: &Path) -> Result<BTreeMap<String, DbImage>, SfmError> {
    let conn =
        Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY).map_err(db_error)?;
    let mut stmt = conn
        .prepare("SELECT image_id, name, camera_id FROM images")
        .map_err(db_error)?;
    let rows = stmt
        .query_map([], |row| {
            Ok((
                row.get::<_, String>(1)?,
                DbImage {
                    image_id: row.get::<_, u32>(0)?,
                    camera_id: row.get::<_, u32>(2)?,
                },
            ))
        })
        .map_err(db_error)?;
    rows.collect::<Result<BTreeMap<_, _>, _>>()
        .map_err(db_error)
}
