//! LMSC trainer: the LMSCNet network in libtorch (tch), its training loop and the ONNX export.
