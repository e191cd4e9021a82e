"""On-device side: numpy, cv2 and ai_edge_litert only. Nothing here imports TensorFlow."""
