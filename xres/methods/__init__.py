"""Matchers behind one small interface (see ``base``): xrcnet, sift, ..."""
