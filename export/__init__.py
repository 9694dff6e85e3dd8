"""dwg.export: freezes trained torch modules into ONNX graphs and writes the avatar as a .usdz."""
