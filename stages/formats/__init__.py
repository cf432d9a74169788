"""File formats: strict readers and writers of clouds, PCPNet text files and model files."""
