"""vismem.runtime"""
