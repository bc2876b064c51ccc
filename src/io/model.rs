//! Model JSON (versioned; schema in `assets/model.schema.json`) and report JSON.
